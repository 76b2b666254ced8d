"""Score a saved pixel model again, under other planner, protocol or filter settings, without
retraining it: the planner's share of one figure's spread, and levers that act at planning time.

The spec defaults to ``cartpole_sampler.py``'s (the ``cartpole`` protocol, iCEM at H 50 on the
learned return); ``SECTION.FIELD=VALUE`` settings change it (``planner.seed=1``,
``planner.horizon=25``, ``protocol.objective=quadratic``, ``protocol.name=episodes`` for
Gymnasium's own starts). ``--velocity-gain K`` filters a previous-action model's belief with a
steady-state gain on the velocity half of its frame latent, ``z ← ẑ + K (z_obs − ẑ)`` with ``ẑ``
the dynamics' prediction from the last belief (``K = 1``: the frames alone, the model's own
``update``); ``--start-mean`` gives an episode's first step the mean one-hot previous action
instead of zeros. ``--goal-weight W`` plans on the learned return plus ``W`` times a latent goal
cost on the frame part of the latent (``QuadraticCost`` around the goal image's code; the
protocol's quadratic objective alone is ``protocol.objective=quadratic``). ``--value`` plans on
the learned return plus a terminal value (``ccmbrl.planning.fit_value``, ``value.*`` settings)
fitted on a fresh set of the spec's training data (``data.*``). ``--trace N`` prints the first
``N`` steps of the first Gymnasium episode: the true state against a quadratic probe of the
belief (fitted on 3,000 held-out transitions).

python benchmarks/experiments/score_saved.py --model m.pt planner.seed=1
python benchmarks/experiments/score_saved.py --model m.pt protocol.name=episodes --trace 30
"""

import types

import numpy as np
import torch

from ccmbrl import evaluation as ev
from ccmbrl import experiment as xp
from ccmbrl.envs import base_env_id
from ccmbrl.evaluation import probe_features
from ccmbrl.models import WorldModel
from ccmbrl.planning import QuadraticCost, RewardObjective
from ccmbrl.planning.model_env import LatentModelEnv
from ccmbrl.tasks import get_task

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


class ReturnAndGoal:
    """Minus the learned return plus ``weight`` times the squared distance of the frame part of
    the latent (its positions and velocities, not the previous action) to the goal image's."""

    needs_start = True

    def __init__(self, model: WorldModel, env, weight: float) -> None:
        n, f = model.latent_dim, model.frame_latent_dim
        goal = ev.goal_latent(env, get_task(base_env_id(env)).goal(), ev.encoder_latent_fn(model))
        z_goal, q = torch.zeros(n), torch.zeros(n)
        z_goal[:f], q[:f] = goal[0, :f], weight
        self.ret, self.goal = RewardObjective(model), QuadraticCost(z_goal, Q=q, R=0.0)

    def __call__(self, z_seq, a_seq, start=None):
        return self.ret(z_seq, a_seq, start=start) + self.goal(z_seq, a_seq)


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
    parser.add_argument("--goal-weight", type=float, default=0.0,
                        help="add this weight times a latent goal cost to the learned return")  # fmt: skip
    parser.add_argument("--value", action="store_true",
                        help="add a terminal value fitted on fresh training data to the return")  # fmt: skip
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
    if args.value and args.goal_weight:
        parser.error("--value and --goal-weight are two objectives: pick one")
    value = None
    if args.value:
        spec = spec if spec.value is not None else spec.replace(value=xp.ValueSpec())
        data = xp.model_dataset(spec, xp.make_dataset(spec, env), env)
        value, info = xp.fit_terminal_value(spec, model, data)
        print("value fit", {k: round(v, 3) for k, v in info.items()}, flush=True)
    if args.goal_weight:
        planner = xp.build_planner(spec, env)
        objective = ReturnAndGoal(model, env, args.goal_weight)
        r = xp.evaluate(spec, ev.LatentMPC(model, planner, objective, env.action_space), env)
    else:
        r = xp.score(spec, model, env, terminal_value=value)
    key = "time_in_goal" if "time_in_goal" in r else "return"
    per = r.get("time_in_goal_per_start", r.get("return_per_start"))
    # the run's seed (seeds=[S]) seeds the starts and, unless planner.seed is set, the planner:
    # a figure from cartpole_sampler.py 'seeds=[1]' is on other starts than this default's
    starts = spec.seed if spec.protocol.seed is None else spec.protocol.seed
    planner_seed = spec.seed if spec.planner.seed is None else spec.planner.seed
    print(f"{args.model} {args.settings} gain {args.velocity_gain} goal weight "
          f"{args.goal_weight} value {args.value} (starts seed {starts}, planner seed {planner_seed}): {key} "
          f"{r[key]:.3f} (per start {np.round(per, 2).tolist()}), "
          f"{r.get('ms_per_action', float('nan')):.1f} ms/action")  # fmt: skip
    if args.trace:
        trace(spec, model, env, args.trace)


if __name__ == "__main__":
    main()
