"""Control quality in one table: oracle / learned on state / learned on pixels, same protocol.

Every row is driven by the same planner (``MPCAgent``'s default, ``icem`` at the task's default
horizon) on the same objective (the env's own return: the oracle's true reward, the learned
models' reward heads), through the same closed-loop runner (``ccmbrl.evaluation.evaluate_control``)
on the same start states:

- pendulum swing-up (PCC starts |θ| ∈ [0.9π, 0.95π] from upright at rest, both signs; goal
  |θ| ≤ π/6; dt = 0.1, 50 steps = 5 s), each row also as a fraction of the *physical limit*,
  which this script computes itself: the fewest steps from each start into the goal under
  |u| ≤ 2 (a search over bang-bang torque sequences with up to three switches on the true
  dynamics), so time-in-goal can be at most ``(steps − n_min + 1) / steps``;
- cart-pole balance (the ``cartpole`` protocol, 50 steps), as a fraction of the oracle's.

Rows: ``StateOracle`` (true dynamics and reward), ``MLP`` (learned on the true state from 15,000
uniform transitions), ``FrameAE`` (learned from two 48×48 frames, 15,000 transitions, the
default pixel model and recipe), and ``E2C`` (the paper's model on its latent quadratic cost).
Training wall time and ms per planning step (1 thread) beside each. Writes
benchmarks/results/control.json.

``--envs`` picks the tables (default ``pendulum,cartpole``, the two above). ``acrobot``,
``mountaincar-continuous`` and ``mountaincar`` (issue 17) have no protocol and no oracle; their
table is the env's own episode return over ``--episodes`` episodes from Gymnasium's own starts
(``env.reset(seed=seed + i)``, run to termination or the env's time limit), for three rows on
the same uniform data (``collect(env, --transitions)``), the same planner (``icem`` at the task's
horizon) and each model's own objective (the predicted return): **random actions**, the **MLP
learned on the true state** (Gymnasium's state observation; planned on the task's known reward
where it has one) and **FrameAE** (the default pixel model with ``FrameAE.task_defaults``),
plus the pixel model's *gain fraction* ``(pixel − random) / (state − random)`` and a held-out
probe of its latent. ``--frame-ae-kwargs '{"blur": 0}'`` varies the pixel model. Without the
pendulum or cart-pole, the JSON goes to ``control_<envs>.json``.

    .venv/bin/python benchmarks/bench_control.py [--quick] [--no-e2c] [--seed 0]
    .venv/bin/python benchmarks/bench_control.py --envs acrobot,mountaincar-continuous \
        [--transitions 15000] [--episodes 5] [--frame-ae-kwargs JSON]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import gymnasium as gym
import numpy as np
import torch
from _common import write_result

import ccmbrl
from ccmbrl import evaluation as ev
from ccmbrl.data import TransitionDataset, collect
from ccmbrl.envs import base_env_id
from ccmbrl.evaluation.protocols import state_features
from ccmbrl.models import E2C, MLP, FrameAE
from ccmbrl.oracle import swingup_limit
from ccmbrl.planning import RewardObjective, StateOracle, make_planner
from ccmbrl.recipes import train_model
from ccmbrl.tasks import get_task

DEFAULT_PLANNER = "icem"  # MPCAgent's default
TARGETS = {  # issues 8 and 9
    "oracle_swingup": 0.60,
    "state_vs_oracle": 0.90,
    "pixel_swingup": 0.45,
    "cartpole_state_vs_oracle": 0.95,
    "cartpole_pixel_vs_oracle": 0.90,
    "pixel_gain_fraction": 0.80,  # issue 17: Acrobot-v1, MountainCarContinuous-v0
}
#: ``--envs`` keys: the protocol tables, then the episode-return tables (issue 17).
PROTOCOL_ENVS = ("pendulum", "cartpole")
EPISODE_ENVS = {
    "acrobot": "ccmbrl/PixelAcrobot-v1",
    "mountaincar-continuous": "ccmbrl/PixelMountainCarContinuous-v0",
    "mountaincar": "ccmbrl/PixelMountainCar-v0",
}


def evaluate_row(name, model, env, protocol, steps, n_starts, *, latent_fn=None, cost=None):
    task = get_task(protocol.base_id)
    horizon = task.default_horizon(task.env_dt(env))
    planner = make_planner(DEFAULT_PLANNER, horizon=horizon, seed=0)
    t = time.perf_counter()
    if isinstance(model, StateOracle):  # built where every entry point builds it
        ctrl = ev.oracle_controller(env, protocol, planner, objective="return", oracle=model)
        res = ev.evaluate_controller(ctrl, env, protocol, steps=steps, n_starts=n_starts)
    else:
        cost = RewardObjective(model) if cost is None else cost
        res = ev.evaluate_control(model, env, planner, protocol, latent_fn=latent_fn, cost=cost,
                                  steps=steps, n_starts=n_starts)  # fmt: skip
    res["ms_per_step"] = 1000 * (time.perf_counter() - t) / (steps * n_starts)
    res["horizon"] = horizon
    return res


def run_task(env_id, protocol_name, dt, n_data, steps, n_starts, args):
    env = gym.make(env_id, **({"dt": dt} if dt else {}))
    protocol = ev.get_protocol(protocol_name)
    oracle = StateOracle(env=env)
    rows = {}
    rows["StateOracle"] = evaluate_row("oracle", oracle, env, protocol, steps, n_starts)
    rows["StateOracle"]["train_s"] = 0.0
    ds = collect(env, n_data, seed=args.seed)

    torch.manual_seed(args.seed)
    mlp = MLP.for_spaces(
        gym.spaces.Box(-np.inf, np.inf, (oracle.latent_dim,)), env.action_space,
        **MLP.task_defaults(get_task(env)),
    )  # fmt: skip
    t = time.perf_counter()
    train_model(mlp, oracle.state_dataset(ds), seed=args.seed, epochs=5 if args.quick else None)
    mlp.eval()
    rows["MLP (state)"] = evaluate_row(
        "mlp", mlp, env, protocol, steps, n_starts, latent_fn=ev.oracle_latent_fn(oracle)
    )
    rows["MLP (state)"]["train_s"] = time.perf_counter() - t

    torch.manual_seed(args.seed)
    fae = FrameAE.for_env(env, **FrameAE.task_defaults(get_task(env)))
    t = time.perf_counter()
    quick = dict(epochs=1, dynamics_epochs=2) if args.quick else {}
    train_model(fae, ds, seed=args.seed, **quick)
    fae.eval()
    train_s = time.perf_counter() - t
    rows["FrameAE (pixels)"] = evaluate_row("frame_ae", fae, env, protocol, steps, n_starts)
    rows["FrameAE (pixels)"]["train_s"] = train_s

    if not args.no_e2c:
        torch.manual_seed(args.seed)
        e2c = E2C.for_env(env)
        t = time.perf_counter()
        train_model(e2c, ds, seed=args.seed, epochs=1 if args.quick else None)
        e2c.eval()
        train_s = time.perf_counter() - t
        goal = ev.goal_latent(env, get_task(env).goal(), ev.encoder_latent_fn(e2c))
        from ccmbrl.planning import QuadraticCost

        cost = QuadraticCost(goal, Q=protocol.q, R=protocol.r)
        rows["E2C (pixels, quadratic)"] = evaluate_row(
            "e2c", e2c, env, protocol, steps, n_starts, cost=cost
        )
        rows["E2C (pixels, quadratic)"]["train_s"] = train_s
    env.close()
    return rows, oracle, protocol


def pendulum_table(args, n_data, steps, n_starts, out):
    """The pendulum swing-up table (issues 8, 9); returns its summary rows."""
    summary = []
    rows, oracle, protocol = run_task(
        "ccmbrl/PixelPendulum-v1", "pendulum-swingup", 0.1, n_data, steps, n_starts, args
    )
    limits = swingup_limit(oracle, protocol.start_states(0, n_starts), steps, protocol.goal_radius)
    limit = float(np.mean(limits))
    print(f"\nPendulum swing-up (dt 0.1, {steps} steps, {n_starts} starts); physical limit "
          f"{limit:.3f} (per start {min(limits):.2f}–{max(limits):.2f})")  # fmt: skip
    table = []
    for name, r in rows.items():
        tig = r["time_in_goal"]
        frac = tig / limit if limit > 0 else float("nan")
        table.append(dict(model=name, time_in_goal=tig, fraction_of_limit=frac,
                          time_in_goal_std=float(np.std(r["time_in_goal_per_start"])),
                          time_in_goal_median=statistics.median(r["time_in_goal_per_start"]),
                          ret=r["return"], ms_per_step=r["ms_per_step"], train_s=r["train_s"],
                          horizon=r["horizon"]))  # fmt: skip
        print(f"  {name:26s} time in goal {tig:.3f} ± {table[-1]['time_in_goal_std']:.2f} "
              f"({frac:5.1%} of limit)  return {r['return']:8.1f}  "
              f"{r['ms_per_step']:5.1f} ms/step  [train {r['train_s']:.0f} s]")  # fmt: skip
    out["tasks"]["pendulum-swingup"] = {"limit": limit, "limits": limits, "rows": table}
    oracle_tig = rows["StateOracle"]["time_in_goal"]
    state_tig = rows["MLP (state)"]["time_in_goal"]
    pixel_tig = rows["FrameAE (pixels)"]["time_in_goal"]
    summary += [
        dict(name="swing-up oracle time-in-goal", value=oracle_tig, unit="",
             target=f">= {TARGETS['oracle_swingup']}", ok=oracle_tig >= TARGETS["oracle_swingup"]),
        dict(name="swing-up oracle ms/step (1 thread)", value=rows["StateOracle"]["ms_per_step"],
             unit="ms", target="<= 20", ok=rows["StateOracle"]["ms_per_step"] <= 20),
        dict(name="swing-up learned-on-state / oracle", value=state_tig / max(oracle_tig, 1e-9),
             unit="x", target=f">= {TARGETS['state_vs_oracle']}",
             ok=state_tig >= TARGETS["state_vs_oracle"] * oracle_tig),
        dict(name="swing-up pixels (FrameAE) time-in-goal", value=pixel_tig, unit="",
             target=f">= {TARGETS['pixel_swingup']}", ok=pixel_tig >= TARGETS["pixel_swingup"]),
        dict(name="swing-up pixels train seconds", value=rows["FrameAE (pixels)"]["train_s"],
             unit="s", target="<= 1200", ok=rows["FrameAE (pixels)"]["train_s"] <= 1200),
        dict(name="swing-up pixels ms/step (1 thread)",
             value=rows["FrameAE (pixels)"]["ms_per_step"], unit="ms", target="<= 20",
             ok=rows["FrameAE (pixels)"]["ms_per_step"] <= 20),
    ]  # fmt: skip
    return summary


def cartpole_table(args, n_data, steps, n_starts, out):
    """The cart-pole balance table (issue 9); returns its summary rows."""
    summary = []
    rows, _, _ = run_task("ccmbrl/PixelCartPole-v1", "cartpole", None, n_data, steps, n_starts,
                          argparse.Namespace(**{**vars(args), "no_e2c": True}))  # fmt: skip
    print(f"\nCart-pole balance ({steps} steps, {n_starts} starts)")
    table = []
    o = rows["StateOracle"]["time_in_goal"]
    for name, r in rows.items():
        tig = r["time_in_goal"]
        table.append(dict(model=name, time_in_goal=tig, fraction_of_oracle=tig / max(o, 1e-9),
                          ms_per_step=r["ms_per_step"], train_s=r["train_s"]))  # fmt: skip
        print(f"  {name:26s} time in goal {tig:.3f} ({tig / max(o, 1e-9):5.1%} of oracle)  "
              f"{r['ms_per_step']:5.1f} ms/step  [train {r['train_s']:.0f} s]")  # fmt: skip
    out["tasks"]["cartpole"] = {"rows": table}
    s_frac = rows["MLP (state)"]["time_in_goal"] / max(o, 1e-9)
    p_frac = rows["FrameAE (pixels)"]["time_in_goal"] / max(o, 1e-9)
    summary += [
        dict(name="cart-pole learned-on-state / oracle", value=s_frac, unit="x",
             target=f">= {TARGETS['cartpole_state_vs_oracle']}",
             ok=s_frac >= TARGETS["cartpole_state_vs_oracle"]),
        dict(name="cart-pole pixels (FrameAE) / oracle", value=p_frac, unit="x",
             target=f">= {TARGETS['cartpole_pixel_vs_oracle']}",
             ok=p_frac >= TARGETS["cartpole_pixel_vs_oracle"]),
    ]  # fmt: skip
    return summary


# ---------------------------------------------------------------------------------------------
# Episode-return tables (issue 17): envs without a protocol, from Gymnasium's own starts
# ---------------------------------------------------------------------------------------------
def gym_episodes(controller, env, n_episodes, seed, max_steps=None):
    """Episode returns of a controller from Gymnasium's own starts.

    Episode ``i`` starts at ``env.reset(seed=seed + i)`` (the controller is reset with the same
    seed) and runs until the env terminates or truncates (its time limit), or ``max_steps``.

    :return: mean and sd of the return, per-episode returns and lengths, ms per action
    """
    returns, lengths, t = [], [], time.perf_counter()
    for i in range(n_episodes):
        controller.reset(seed + i)
        obs, info = env.reset(seed=seed + i)
        ret, steps, done = 0.0, 0, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(controller.act(obs, info))
            ret, steps = ret + float(reward), steps + 1
            done = terminated or truncated or (max_steps is not None and steps >= max_steps)
        returns.append(ret)
        lengths.append(steps)
    elapsed = time.perf_counter() - t
    print(f"    {type(controller).__name__}: returns {[round(r, 1) for r in returns]}, "
          f"{elapsed:.0f} s", flush=True)  # fmt: skip
    return dict(ret=float(np.mean(returns)), ret_std=float(np.std(returns)), returns=returns,
                lengths=lengths, ms_per_step=1000 * elapsed / max(sum(lengths), 1),
                eval_s=elapsed)  # fmt: skip


def state_dataset(ds, base_id):
    """The same transitions with Gymnasium's state observation (angles as cos/sin, as
    Acrobot-v1 observes them; MountainCar's (x, v) as is) instead of the frames."""
    obs = state_features(np.asarray(ds.state), base_id)
    nxt = state_features(np.asarray(ds.next_state), base_id)
    return TransitionDataset.from_tensors(
        obs=torch.as_tensor(obs, dtype=torch.float32),
        next_obs=torch.as_tensor(nxt, dtype=torch.float32),
        action=ds.action, reward=ds.reward, terminated=ds.terminated,
        observation_space=gym.spaces.Box(-np.inf, np.inf, (obs.shape[-1],), np.float32),
        action_space=ds.action_space,
        meta={**dict(getattr(ds, "meta", None) or {}), "observation": "state"},
    )  # fmt: skip


def state_latent_fn(base_id):
    """``(obs, info) -> (1, d)``: the state observation of ``info["state"]``."""

    def latent(obs, info):
        z = state_features(np.asarray(info["state"], dtype=np.float64)[None], base_id)
        return torch.as_tensor(z, dtype=torch.float32)

    return latent


def run_episode_task(key, args):
    """Random / state MLP / FrameAE on one env's own episode return; the gain fraction."""
    env = gym.make(EPISODE_ENVS[key])
    base, task = base_env_id(env), get_task(env)
    horizon = args.horizon or task.default_horizon(task.env_dt(env))
    n_data = 1_000 if args.quick else args.transitions
    n_ep = 1 if args.quick else args.episodes
    max_steps = 30 if args.quick else None

    def planner():
        return make_planner(DEFAULT_PLANNER, horizon=horizon, seed=0)

    t = time.perf_counter()
    ds = collect(env, n_data, seed=args.seed)  # uniform states: covers MountainCar's flag
    collect_s = time.perf_counter() - t
    term = float(torch.as_tensor(ds.terminated).float().mean())
    data_facts = dict(transitions=n_data, collect_s=collect_s, terminated_frac=term,
                      reward_mean=float(torch.as_tensor(ds.reward).float().mean()))  # fmt: skip
    print(f"\n{base} from pixels ({EPISODE_ENVS[key]}): {n_data} uniform transitions "
          f"(terminal {data_facts['terminated_frac']:.1%}), {n_ep} episodes from Gymnasium's "
          f"starts, {DEFAULT_PLANNER} H = {horizon}", flush=True)  # fmt: skip
    rows = {}
    rows["random actions"] = gym_episodes(
        ev.RandomController(env.action_space, seed=args.seed), env, n_ep, args.seed, max_steps
    )
    rows["random actions"]["train_s"] = 0.0
    probe, probe_lin = {}, {}
    if "state" in args.rows:
        rows["MLP (state)"] = state_row(ds, env, base, task, planner, n_ep, max_steps, args)
    if "pixel" in args.rows:
        rows["FrameAE (pixels)"], probe, probe_lin = pixel_row(
            ds, env, task, planner, n_ep, max_steps, args
        )
    env.close()
    return episode_table(key, base, horizon, n_ep, data_facts, rows, probe, probe_lin)


def state_row(ds, env, base, task, planner, n_ep, max_steps, args):
    """The MLP learned on the true state, planned on its predicted (or the known) return."""
    torch.manual_seed(args.seed)
    sds = state_dataset(ds, base)
    mlp_kwargs = MLP.task_defaults(task)
    mlp = MLP.for_spaces(sds.observation_space, env.action_space, **mlp_kwargs)
    t = time.perf_counter()
    train_model(mlp, sds, seed=args.seed, epochs=5 if args.quick else None)
    mlp.eval()
    train_s = time.perf_counter() - t
    ctrl = ev.LatentMPC(mlp, planner(), RewardObjective(mlp), env.action_space,
                        latent_fn=state_latent_fn(base))  # fmt: skip
    row = gym_episodes(ctrl, env, n_ep, args.seed, max_steps)
    row.update(train_s=train_s, model_kwargs=mlp_kwargs)
    return row


def pixel_row(ds, env, task, planner, n_ep, max_steps, args):
    """FrameAE (the task's defaults, ``--frame-ae-kwargs`` over them) and its latent probe."""
    torch.manual_seed(args.seed)
    fae_kwargs = {**FrameAE.task_defaults(task), **args.frame_ae_kwargs}
    fae = FrameAE.for_env(env, **fae_kwargs)
    t = time.perf_counter()
    quick = dict(epochs=1, dynamics_epochs=2) if args.quick else {}
    train_model(fae, ds, seed=args.seed, **quick)
    fae.eval()
    train_s = time.perf_counter() - t
    ctrl = ev.LatentMPC(fae, planner(), RewardObjective(fae), env.action_space)
    row = gym_episodes(ctrl, env, n_ep, args.seed, max_steps)
    row.update(train_s=train_s, model_kwargs=fae_kwargs)
    # does the latent hold the state? held-out probe on fresh uniform frames
    probe_ds = collect(env, 400 if args.quick else 2_000, seed=args.seed + 10_000)
    probe = {k.removeprefix("probe/r2_"): v for k, v in ev.probe_r2(fae, probe_ds).items()}
    probe_lin = {k.removeprefix("probe/r2_"): v
                 for k, v in ev.probe_r2(fae, probe_ds, quadratic=False).items()}  # fmt: skip
    return row, probe, probe_lin


def episode_table(key, base, horizon, n_ep, data_facts, rows, probe, probe_lin):
    """Print and return one episode-return table and its summary row."""
    nan = {"ret": float("nan")}
    r0, rs, rp = (rows.get(k, nan)["ret"]
                  for k in ("random actions", "MLP (state)", "FrameAE (pixels)"))  # fmt: skip
    gain = (rp - r0) / (rs - r0) if abs(rs - r0) > 1e-9 else float("nan")
    print(f"  {'model':20s} {'return':>17s}  {'length':>7s}  {'ms/action':>9s}  train")
    table = []
    for name, r in rows.items():
        table.append(dict(model=name, ret=r["ret"], ret_std=r["ret_std"], returns=r["returns"],
                          lengths=r["lengths"], ms_per_step=r["ms_per_step"],
                          train_s=r["train_s"], eval_s=r["eval_s"],
                          model_kwargs=r.get("model_kwargs")))  # fmt: skip
        print(f"  {name:20s} {r['ret']:8.1f} ± {r['ret_std']:6.1f}  {np.mean(r['lengths']):7.0f}"
              f"  {r['ms_per_step']:9.1f}  {r['train_s']:5.0f} s")  # fmt: skip
    print(f"  gain fraction (pixel − random) / (state − random): {gain:.3f}")
    if probe:
        print("  FrameAE latent probe R² (quadratic / linear): " + ", ".join(
            f"{k} {probe[k]:.3f} / {probe_lin[k]:.3f}" for k in probe))  # fmt: skip
    result = dict(env_id=EPISODE_ENVS[key], base_id=base, horizon=horizon, episodes=n_ep,
                  data=data_facts, rows=table, gain_fraction=gain, probe_r2=probe,
                  probe_r2_linear=probe_lin)  # fmt: skip
    summary = [dict(name=f"{base} pixels gain fraction", value=gain, unit="",
                    target=f">= {TARGETS['pixel_gain_fraction']}",
                    ok=bool(gain >= TARGETS["pixel_gain_fraction"]))]  # fmt: skip
    return result, summary


def main() -> None:
    """Train the models, run every row, print the tables and write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    # fmt: off
    parser.add_argument("--quick", action="store_true", help="tiny budget (smoke run)")
    parser.add_argument("--no-e2c", action="store_true", help="skip the E2C row (slow to train)")
    parser.add_argument("--seed", type=int, default=0, help="seed of data and models")
    all_envs = ", ".join(PROTOCOL_ENVS + tuple(EPISODE_ENVS))
    parser.add_argument("--envs", default=",".join(PROTOCOL_ENVS),
                        help=f"comma-separated tables, of {all_envs}")
    parser.add_argument("--transitions", type=int, default=15_000,
                        help="uniform transitions per episode-return env")
    parser.add_argument("--episodes", type=int, default=5,
                        help="evaluation episodes per row of the episode-return envs")
    parser.add_argument("--frame-ae-kwargs", type=json.loads, default={},
                        help="FrameAE keyword arguments over the task's, as JSON (episode envs)")
    parser.add_argument("--horizon", type=int, default=None,
                        help="planning horizon of the episode envs (default: the task's)")
    parser.add_argument("--rows", default="state,pixel",
                        help="learned rows of the episode envs (random actions always run)")
    # fmt: on
    args = parser.parse_args()
    envs = [e.strip() for e in args.envs.split(",") if e.strip()]
    unknown = sorted(set(envs) - set(PROTOCOL_ENVS) - set(EPISODE_ENVS))
    if unknown or not envs:
        parser.error(f"--envs {args.envs!r}: unknown {unknown}; choose from {all_envs}")
    args.rows = {r.strip() for r in args.rows.split(",") if r.strip()}
    if args.rows - {"state", "pixel"}:
        parser.error(f"--rows {sorted(args.rows)}: use state, pixel or both")
    if not isinstance(args.frame_ae_kwargs, dict):
        parser.error(f"--frame-ae-kwargs {args.frame_ae_kwargs!r} must be a JSON object")
    torch.set_num_threads(1)  # measured: planning is fastest on 1 thread (docs/planners.md)
    n_data = 1_000 if args.quick else 15_000
    n_starts, steps = (2, 10) if args.quick else (10, 50)

    out = {"topic": "control", "quick": args.quick, "seed": args.seed, "tasks": {}}
    summary = []
    t0 = time.perf_counter()
    if "pendulum" in envs:
        summary += pendulum_table(args, n_data, steps, n_starts, out)
    if "cartpole" in envs:
        summary += cartpole_table(args, n_data, steps, n_starts, out)
    for key in envs:
        if key in EPISODE_ENVS:
            out["tasks"][key], rows = run_episode_task(key, args)
            summary += rows
    command = "python benchmarks/bench_control.py" + (" --quick" if args.quick else "")
    if envs != list(PROTOCOL_ENVS):
        command += f" --envs {','.join(envs)}"
    if any(k in EPISODE_ENVS for k in envs):
        command += f" --transitions {args.transitions} --episodes {args.episodes}"
        if args.frame_ae_kwargs:
            command += f" --frame-ae-kwargs '{json.dumps(args.frame_ae_kwargs)}'"
        if args.horizon:
            command += f" --horizon {args.horizon}"
        if args.rows != {"state", "pixel"}:
            command += f" --rows {','.join(sorted(args.rows))}"
    out.update(
        command=command,
        ccmbrl_version=ccmbrl.__version__,
        planner=DEFAULT_PLANNER,
        transitions=n_data,
        wall_s=time.perf_counter() - t0,
        summary=summary,
    )
    protocol_tables = any(k in PROTOCOL_ENVS for k in envs)
    tag = "".join(f"_{k}{v}" for k, v in sorted(args.frame_ae_kwargs.items()))
    tag += f"_h{args.horizon}" if args.horizon else ""
    tag += "" if args.rows == {"state", "pixel"} else "_" + "_".join(sorted(args.rows))
    tag = "".join(c for c in tag if c.isalnum() or c in "_.")  # a file name
    topic = "control" if protocol_tables else "control_" + "_".join(envs).replace("-", "_") + tag
    print(f"wrote {write_result(topic, out)}")


if __name__ == "__main__":
    main()
