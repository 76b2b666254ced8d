"""A supervised ceiling: how well can a small CNN, trained *with* the true states, read the state
from a pixel env's two-frame observation? No unsupervised encoder can do better than the
information the frames hold, so this separates "the renderer hides it" from "the model misses it".

python benchmarks/experiments/pixel_ceiling.py env.id=ccmbrl/PixelCartPole-v1 --pool POOL --epochs EPOCHS

POOL: average-pooling factor of the frames (1: as rendered; 2: FrameAE's default downsample).
Prints the held-out R² per state dimension after every epoch (the spec's data: 15,000 uniform
transitions to train, 2,000 others to test; ``data.n`` / ``data.held_out`` change them).
"""

import time

import numpy as np
import torch
from torch import nn

from ccmbrl import experiment as xp

SPEC = xp.ExperimentSpec(
    env=xp.EnvSpec("ccmbrl/PixelCartPole-v1"),
    data=xp.DataSpec(n=15_000, held_out=2_000),
)

parser = xp.spec_parser(SPEC, __doc__)
parser.add_argument("--pool", type=int, default=1, help="average-pooling factor of the frames")
parser.add_argument("--epochs", type=int, default=15, help="training epochs of the CNN")
spec, args = xp.spec_from_argv(parser)
pool, epochs = args.pool, args.epochs
torch.set_num_threads(1)
torch.manual_seed(0)
env = xp.make_env(spec)
train, test = xp.make_dataset(spec, env), xp.make_dataset(spec, env, split="held_out")


def pixels_and_states(ds):
    x = torch.as_tensor(np.asarray(ds.obs)).float() / 255.0
    if pool > 1:
        x = nn.functional.avg_pool2d(x, pool)
    return x, torch.as_tensor(np.asarray(ds.state)).float()


x_train, y_train = pixels_and_states(train)
x_test, y_test = pixels_and_states(test)
mu, sd = y_train.mean(0), y_train.std(0)
net = nn.Sequential(
    nn.Conv2d(x_train.shape[1], 32, 5, 2, 2),
    nn.ReLU(),
    nn.Conv2d(32, 32, 3, 2, 1),
    nn.ReLU(),
    nn.Conv2d(32, 32, 3, 2, 1),
    nn.ReLU(),
    nn.Flatten(),
    nn.LazyLinear(256),
    nn.ReLU(),
    nn.Linear(256, y_train.shape[1]),
)
net(x_train[:2])
opt = torch.optim.Adam(net.parameters(), 1e-3)
t = time.perf_counter()
for epoch in range(epochs):
    for rows in torch.randperm(len(x_train)).split(128):
        loss = ((net(x_train[rows]) - (y_train[rows] - mu) / sd) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pred = torch.cat([net(x) for x in x_test.split(512)]) * sd + mu
        r2 = 1 - ((pred - y_test) ** 2).mean(0) / y_test.var(0)
    print(
        f"epoch {epoch + 1} [{time.perf_counter() - t:.0f} s] held-out R² per state dim",
        [round(v, 3) for v in r2.tolist()],
        flush=True,
    )
