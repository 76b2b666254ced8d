"""Why the online pixel agent fails: learn, save the model, probe its latent, run the swing-up
protocol, then refit only its inner dynamics on uniform-state data and run it again.

python benchmarks/experiments/online_pixel_diagnosis.py --steps 5000 [--out out.pt] [--refit-dynamics-epochs 100]

``--refit-dynamics-epochs`` sets the agent's refits' ``refit_dynamics_epochs`` for the run (a
FrameAE subclass with that recipe: the library's defaults stay as they are for every other caller).
The spec sets the env (Gymnasium's dt = 0.05: the protocol runs 100 steps, H = 40), the uniform
data of the refit (``data.n``, seed 0), the probe's held-out data (seed 1), the planner and the
protocol; ``model.dynamics_epochs`` is the epochs of the refit on uniform data.
"""

import time

import gymnasium as gym
import torch
from stable_baselines3.common.evaluation import evaluate_policy

from ccmbrl import experiment as xp
from ccmbrl.agents import MPCAgent
from ccmbrl.models import FrameAE
from ccmbrl.recipes import fit_dynamics

SPEC = xp.ExperimentSpec(
    env=xp.EnvSpec("ccmbrl/PixelPendulum-v1"),
    data=xp.DataSpec(n=15_000, held_out=2_000),
    model=xp.ModelSpec("FrameAE", dynamics_epochs=60),
    planner=xp.PlannerSpec("icem", horizon=40, seed=0),
    protocol=xp.ProtocolSpec("pendulum-swingup", steps=100),
)

torch.set_num_threads(1)
parser = xp.spec_parser(SPEC, __doc__)
parser.add_argument("--steps", type=int, required=True, help="env steps of agent.learn")
parser.add_argument("--out", default="online_pixel_model.pt", help="where the model is saved")
parser.add_argument("--refit-dynamics-epochs", type=int, default=None,
                    help="the agent's refits' latent-dynamics epochs (default: FrameAE's recipe)")  # fmt: skip
spec, args = xp.spec_from_argv(parser)
model_class = FrameAE
if args.refit_dynamics_epochs is not None:

    class model_class(FrameAE):  # noqa: N801  (the same model with another refit recipe)
        train_defaults = {**FrameAE.train_defaults,
                          "refit_dynamics_epochs": args.refit_dynamics_epochs}  # fmt: skip


agent = MPCAgent(model_class, env=spec.env.id, seed=0)
t = time.perf_counter()
agent.learn(args.steps)
print(
    f"learn {time.perf_counter() - t:.0f} s; training returns",
    [round(e["r"]) for e in agent.ep_info_buffer],
)
model = agent.world_model
model.save(args.out)
env = xp.make_env(spec)
probe = xp.probe(model, xp.make_dataset(spec, env, split="held_out"))["quadratic"]
print("probe", {k: round(v, 3) for k, v in probe.items()})
eval_env = gym.make(spec.env.id)
eval_env.reset(seed=123)
mean, std = evaluate_policy(agent, eval_env, n_eval_episodes=5, deterministic=True)
print(f"online agent: return {mean:.1f} ± {std:.1f} (5 episodes)")
print(f"swing-up protocol, the online model: time in goal "
      f"{xp.score(spec, model, env)['time_in_goal']:.3f}")  # fmt: skip
fit_dynamics(model, xp.make_dataset(spec, env), epochs=spec.model.dynamics_epochs, seed=0)
model.eval()
print(f"swing-up protocol, inner dynamics refit on {spec.data.n:,} uniform: "
      f"{xp.score(spec, model, env)['time_in_goal']:.3f}")  # fmt: skip
