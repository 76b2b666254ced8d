"""Train E2C on pixel pendulum data: a β = 0 base, then a β = 0.5 fine-tune (the paper's protocol).

Run: ``.venv/bin/python examples/train_e2c.py`` (add ``--quick`` for a smoke run); TensorBoard runs
land in ``runs/E2C_<N>``, models in ``checkpoints/``.
"""

import argparse

from ccmbrl.data import collect
from ccmbrl.losses import ControllabilityLoss
from ccmbrl.models import E2C
from ccmbrl.training import evaluate, fit

parser = argparse.ArgumentParser()
parser.add_argument("--quick", action="store_true")
args = parser.parse_args()
n, epochs = (1_000, 2) if args.quick else (15_000, 20)

ds = collect("ccmbrl/PixelPendulum-v1", n, sampler="uniform", seed=0, progress_bar=True)
train, test = ds[: int(0.9 * n)], ds[int(0.9 * n) :]

base = E2C.for_env("ccmbrl/PixelPendulum-v1")
fit(
    base,
    train,
    epochs=epochs,
    seed=0,
    tensorboard_log="runs",
    progress_bar=True,
    checkpoint="checkpoints/e2c_base.pt",
)

tuned = E2C.for_env("ccmbrl/PixelPendulum-v1")
fit(
    tuned,
    train,
    plugins=[ControllabilityLoss(beta=0.5)],
    epochs=max(1, epochs // 4),
    seed=0,
    init_from="checkpoints/e2c_base.pt",
    tensorboard_log="runs",
    progress_bar=True,
    checkpoint="checkpoints/e2c_beta0.5.pt",
)

probe = [ControllabilityLoss(beta=0.0)]
for name, model in (("base", base), ("beta=0.5", tuned)):
    m = evaluate(model, test, plugins=probe)
    print(
        f"{name}: held-out recon BCE {m['train/recon_bce']:.1f}, "
        f"ln det W {m['controllability/log_det_W']:.2f}"
    )
