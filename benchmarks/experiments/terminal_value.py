"""A learned terminal value on a sparse task: the value's own greedy policy, and MPC with and
without it at several horizons, one trained model and one value fit for every row.

The hypothesis (docs/why-control.md §7): on Acrobot and the mountain cars a plan of the task's
horizon seldom reaches the reward, so every plan predicts the same return; a value of the last
latent, learned from the data's transitions (``ccmbrl.planning.fit_value``), gives the search a
direction, and a short horizon trusts the model's rollout less.

python benchmarks/experiments/terminal_value.py --horizons 5,20 \
    [env.id=ccmbrl/PixelMountainCar-v0] [model.name=FrameAE model.observation=pixels] \
    [value.steps=20000] [--save m.pt]
python benchmarks/experiments/terminal_value.py env.id=ccmbrl/PixelPendulum-v1 \
    'env.kwargs={"dt": 0.1}' protocol.name=pendulum-swingup protocol.n_starts=10 \
    model.name=FrameAE model.observation=pixels --horizons 5,20
"""

import time

import numpy as np
import torch

from ccmbrl import evaluation as ev
from ccmbrl import experiment as xp

SPEC = xp.ExperimentSpec(
    env=xp.EnvSpec("ccmbrl/PixelAcrobot-v1"),
    data=xp.DataSpec(n=15_000),
    model=xp.ModelSpec("MLP", observation="features"),
    value=xp.ValueSpec(),
    planner=xp.PlannerSpec("icem", seed=0),
    protocol=xp.ProtocolSpec(xp.EPISODES, n_starts=5, seed=0),
)

parser = xp.spec_parser(SPEC, __doc__)
parser.add_argument("--horizons", default="5,20", help="comma-separated planning horizons")
parser.add_argument("--save", default=None, help="save the trained model here")
torch.set_num_threads(1)
spec, args = xp.spec_from_argv(parser)
env = xp.make_env(spec)
model, data, times = xp.trained_model(spec, env)
print(f"train {times['train_s']:.0f} s", flush=True)
if args.save:
    print("saved", model.save(args.save), flush=True)
t = time.perf_counter()
value, info = xp.fit_terminal_value(spec, model, data)
print(f"value fit {time.perf_counter() - t:.0f} s", {k: round(v, 3) for k, v in info.items()})


def show(label: str, res: dict) -> None:
    if "time_in_goal" in res:  # a protocol of the env (protocol.name=pendulum-swingup, …)
        print(f"{label}: time in goal {res['time_in_goal']:.3f} ± "
              f"{np.std(res['time_in_goal_per_start']):.2f}, return {res['return']:.1f}, "
              f"{res.get('ms_per_action', float('nan')):.1f} ms/action", flush=True)  # fmt: skip
        return
    returns = [round(r, 1) for r in res["return_per_start"]]
    print(f"{label}: return {np.mean(returns):.1f} ± {np.std(returns):.1f} {returns}, "
          f"lengths {res['lengths']}, {res['eval_s']:.0f} s", flush=True)  # fmt: skip


greedy = ev.ValueController(model, value, env.action_space, latent_fn=xp.latent_fn(spec, env))
show("greedy on the value", xp.evaluate(spec, greedy, env))
for h in (int(x) for x in args.horizons.split(",")):
    at_h = spec.replace(planner={"horizon": h})
    show(f"H={h} + value", xp.score(at_h, model, env, terminal_value=value))
    show(f"H={h} return only", xp.score(at_h, model, env))
