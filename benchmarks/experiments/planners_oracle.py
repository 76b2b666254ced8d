import sys
import time

import gymnasium as gym
import numpy as np
import torch

from ccmbrl import evaluation as ev
from ccmbrl.planning import StateOracle, make_planner

torch.set_num_threads(1)
env = gym.make("ccmbrl/PixelPendulum-v1", dt=0.1)
prot = ev.get_protocol("pendulum-swingup")
oracle = StateOracle(env=env)
cost = ev.oracle_cost(oracle, env, prot)
for spec in sys.argv[1:]:
    name, *kv = spec.split(",")
    kw = {k: (float(v) if "." in v else int(v)) for k, v in (x.split("=") for x in kv)}
    pl = make_planner(name, seed=0, **kw)
    t = time.perf_counter()
    r = ev.evaluate_control(
        oracle,
        env,
        pl,
        prot,
        latent_fn=ev.oracle_latent_fn(oracle),
        cost=cost,
        steps=50,
        n_starts=10,
    )
    dt = (time.perf_counter() - t) / 500 * 1000
    print(
        f"{spec:50s} tig {r['time_in_goal']:.3f} ± {np.std(r['time_in_goal_per_start']):.2f}  {dt:.1f} ms/step",
        flush=True,
    )
