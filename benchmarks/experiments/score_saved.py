"""Score a saved pixel model again, under other planner, protocol or filter settings, without
retraining it: the planner's share of one figure's spread, and levers that act at planning time.

The spec defaults to ``cartpole_sampler.py``'s (the ``cartpole`` protocol, iCEM at H 50 on the
learned return); ``SECTION.FIELD=VALUE`` settings change it (``planner.seed=1``,
``planner.horizon=25``, ``protocol.objective=quadratic``, ``protocol.name=episodes`` for
Gymnasium's own starts). ``--velocity-gain K`` filters a previous-action model's belief with a
steady-state gain on the velocity half of its frame latent, ``z ← ẑ + K (z_obs − ẑ)`` with ``ẑ``
the dynamics' prediction from the last belief (``K = 1``: the frames alone, the model's own
``update``); ``--start-mean`` gives an episode's first step the mean one-hot previous action
instead of zeros. ``--trace N`` prints the first ``N`` steps of the first Gymnasium episode: the true
state against a quadratic probe of the belief (fitted on 3,000 held-out transitions).

python benchmarks/experiments/score_saved.py --model m.pt planner.seed=1
python benchmarks/experiments/score_saved.py --model m.pt protocol.name=episodes --trace 30
"""

import types

import numpy as np
import torch

from ccmbrl import experiment as xp
from ccmbrl.evaluation import probe_features
from ccmbrl.models import WorldModel
from ccmbrl.planning.model_env import LatentModelEnv

SPEC = xp.ExperimentSpec(
    env=xp.EnvSpec("ccmbrl/PixelCartPole-v1"),
    model=xp.ModelSpec("FrameAE"),
    planner=xp.PlannerSpec("icem", horizon=50),
    protocol=xp.ProtocolSpec("cartpole"),
)


def velocity_gain_filter(model: WorldModel, gain: float, start_mean: bool = False) -> None:
    """Make ``model.update`` a steady-state filter with ``gain`` on the velocity half of the
    frame latent (the position half is read from the frames); the belief carries a flag for
    "has seen a frame", so an episode's first frame is encoded alone (with ``start_mean``, with
    the mean of the one-hot actions in place of the zeros an episode starts with)."""
    n, f = model.latent_dim, model.frame_latent_dim
    k = torch.cat([torch.ones(f // 2), torch.full((f - f // 2,), float(gain))])

    def init_belief(self, batch):
        return torch.zeros(batch, n + 1)

    def update(self, belief, obs, action):
        action = torch.as_tensor(action, dtype=torch.float32).reshape(len(belief), -1)
        fresh = belief[:, -1:] == 0
        if start_mean:
            unknown = fresh & (action.abs().sum(-1, keepdim=True) == 0)
            action = torch.where(unknown, torch.full_like(action, 1 / action.shape[-1]), action)
        z_obs = self._frames_latent(obs)
        z_pred = self.transition(belief[:, :n], action)[:, :f]
        z = torch.where(fresh, z_obs, z_pred + k * (z_obs - z_pred))
        return torch.cat([z, action, torch.ones(len(z), 1)], -1)

    def belief_latent(self, belief):
        return belief[:, :n]

    for name, fn in (
        ("init_belief", init_belief),
        ("update", update),
        ("belief_latent", belief_latent),
    ):
        setattr(model, name, types.MethodType(fn, model))


def trace(spec: xp.ExperimentSpec, model: WorldModel, env, steps: int) -> None:
    """Print the true state and a probe of the model's belief along the first episode."""
    held = xp.make_dataset(spec.override("data.n=3000", "data.seed=1"), env)
    le = LatentModelEnv(model, env.action_space)
    with torch.no_grad():
        prev = torch.as_tensor(held.prev_action) if held.prev_action is not None else None
        obs_h = torch.as_tensor(held.obs)
        z = model.update(model.init_belief(len(obs_h)), obs_h, prev)
        z = model.belief_latent(z).double().numpy()
    states = np.asarray(held.state)
    coef, *_ = np.linalg.lstsq(probe_features(z), states, rcond=None)
    r2 = 1 - ((probe_features(z) @ coef - states) ** 2).mean(0) / states.var(0)
    print("probe R² (in sample):", np.round(r2, 3).tolist())
    controller = xp.make_controller(spec.override("protocol.name=episodes"), model, env)
    controller.reset(0)
    obs, info = env.reset(seed=0)
    belief, action = model.init_belief(1), torch.zeros(1, le.actions.dim)
    for t in range(steps):
        with torch.no_grad():
            belief = model.update(belief, torch.as_tensor(obs)[None], action)
            p = probe_features(model.belief_latent(belief).double().numpy()) @ coef
        a = controller.act(obs, info)
        s = info["state"]
        print(f"t {t:3d}  x {s[0]:+.2f}  ẋ {s[1]:+.2f} ({p[0, 1]:+.2f})  θ {np.degrees(s[2]):+6.1f}° "
              f"({np.degrees(p[0, 2]):+6.1f}°)  θ̇ {s[3]:+.2f} ({p[0, 3]:+.2f})  action {a}")  # fmt: skip
        obs, _, terminated, truncated, info = env.step(a)
        action = le.to_model(np.asarray(a)).reshape(1, -1)
        if terminated or truncated:
            print(f"ended after {t + 1} steps")
            break


def main() -> None:
    """Load, score (and trace) the model; print one line."""
    parser = xp.spec_parser(SPEC, __doc__)
    parser.add_argument("--model", required=True, help="a model saved with WorldModel.save")
    parser.add_argument("--velocity-gain", type=float, default=None,
                        help="steady-state filter gain on the velocity (previous-action models)")  # fmt: skip
    parser.add_argument("--start-mean", action="store_true",
                        help="an episode's first previous action: the mean one-hot, not zeros")  # fmt: skip
    parser.add_argument("--trace", type=int, default=0, help="trace this many steps (0: none)")
    torch.set_num_threads(1)
    spec, args = xp.spec_from_argv(parser)
    env = xp.make_env(spec)
    model = WorldModel.load(args.model).eval()
    if args.velocity_gain is not None or args.start_mean:
        if not getattr(model, "previous_action", False):
            parser.error("--velocity-gain and --start-mean need a FrameAE(previous_action=True)")
        gain = 1.0 if args.velocity_gain is None else args.velocity_gain
        velocity_gain_filter(model, gain, args.start_mean)
    r = xp.score(spec, model, env)
    key = "time_in_goal" if "time_in_goal" in r else "return"
    per = r.get("time_in_goal_per_start", r.get("return_per_start"))
    print(f"{args.model} {args.settings} gain {args.velocity_gain}: {key} {r[key]:.3f} "
          f"(per start {np.round(per, 2).tolist()}), {r['ms_per_action']:.1f} ms/action")  # fmt: skip
    if args.trace:
        trace(spec, model, env, args.trace)


if __name__ == "__main__":
    main()
