"""Control quality in one table: oracle / learned on state / learned on pixels, same protocol.

Every row is driven by the same planner (``MPCAgent``'s default, ``icem`` at the task's default
horizon) on the same objective (the env's own return: the oracle's true reward, the learned
models' reward heads), through the same closed-loop runner (``ccmbrl.evaluation.evaluate_control``)
on the same start states; each row is an experiment spec run with the steps of
:mod:`ccmbrl.experiment` (``make_dataset``, ``build_model``, ``train``, ``score``):

- pendulum swing-up (PCC starts |θ| ∈ [0.9π, 0.95π] from upright at rest, both signs; goal
  |θ| ≤ π/6; dt = 0.1, 50 steps = 5 s), each row also as a fraction of the *physical limit*,
  which this script computes itself: the fewest steps from each start into the goal under
  |u| ≤ 2 (a search over bang-bang torque sequences with up to three switches on the true
  dynamics), so time-in-goal can be at most ``(steps − n_min + 1) / steps``;
- cart-pole balance (the ``cartpole`` protocol, 50 steps), as a fraction of the oracle's.

Rows: ``StateOracle`` (true dynamics and reward), random actions (the floor a learned row must
clear), ``MLP`` (learned on the true state from 15,000 uniform transitions), ``FrameAE`` (learned
from the env's frames, 15,000 transitions, the default pixel model and recipe), and ``E2C``
(the paper's model on its latent quadratic cost). Training wall time and ms per planning step
(1 thread) beside each. Writes benchmarks/results/control.json.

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

``--value`` scores every learned row a second time, as "… + value", with a terminal value fitted
on the same data (:func:`ccmbrl.planning.fit_value`, ``ValueSpec()``) added to its objective;
``--horizon H`` plans every row at ``H`` steps.

    .venv/bin/python benchmarks/bench_control.py [--quick] [--no-e2c] [--seed 0] [--value]
    .venv/bin/python benchmarks/bench_control.py --envs acrobot,mountaincar-continuous \
        [--transitions 15000] [--episodes 5] [--frame-ae-kwargs JSON] [--env-kwargs JSON] \
        [--horizon H] [--value]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch
from _common import write_result

import ccmbrl
from ccmbrl import experiment as xp
from ccmbrl.envs import base_env_id
from ccmbrl.models import MLP, FrameAE
from ccmbrl.oracle import swingup_limit
from ccmbrl.planning import resolve_horizon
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


def value_spec(args):
    """The terminal value of ``--value`` (``--value-kwargs`` over ``fit_value``'s defaults)."""
    return xp.ValueSpec(steps=200 if args.quick else 20_000, kwargs=args.value_kwargs)


def base_spec(env_id, protocol, n_data, steps, n_starts, args, *, dt=None, horizon=None):
    """The spec every row of one table shares: the env, the data, the planner and the protocol
    (planner and start states at seed 0, the data and models at ``--seed``)."""
    return xp.ExperimentSpec(
        env=xp.EnvSpec(env_id, {**({"dt": dt} if dt else {}), **args.env_kwargs}),
        data=xp.DataSpec(n=n_data),
        planner=xp.PlannerSpec(DEFAULT_PLANNER, horizon=horizon, seed=0),
        protocol=xp.ProtocolSpec(protocol, n_starts=n_starts, steps=steps, seed=0),
        seeds=[args.seed],
    )


def learned_row(spec, env, ds, **model):
    """Build, train and score one model of the table on its dataset; returns its score row
    and the model. Where the spec has a ``value`` (``--value``), a learned row is scored a
    second time with a terminal value fitted on the same data, under ``row["with_value"]``."""
    spec = spec.replace(model=model)
    m = xp.build_model(spec, env)
    train_s = 0.0
    if spec.model.name not in (xp.ORACLE, xp.RANDOM):  # nothing to train (nor to import for it)
        t = time.perf_counter()
        data = xp.model_dataset(spec, ds, env)
        xp.train(spec, m, data)
        train_s = time.perf_counter() - t
    if m is not None:
        m.eval()
    row = xp.score(spec, m, env)
    row.update(train_s=train_s, ms_per_step=row["ms_per_action"])
    if spec.value is not None and spec.model.name not in (xp.ORACLE, xp.RANDOM):
        t = time.perf_counter()
        v, info = xp.fit_terminal_value(spec, m, data)
        value_s = time.perf_counter() - t
        vrow = xp.score(spec, m, env, terminal_value=v)
        vrow.update(train_s=train_s + value_s, value_s=value_s, value_fit=info,
                    ms_per_step=vrow["ms_per_action"],
                    value_spec=spec.value.to_dict())  # fmt: skip
        row["with_value"] = vrow
    return row, m


def run_task(env_id, dt, n_data, steps, n_starts, args):
    """The rows of one protocol table, scored on the protocol the env's record names
    (``ccmbrl.evaluation.default_protocol``)."""
    spec = base_spec(env_id, None, n_data, steps, n_starts, args, dt=dt, horizon=args.horizon)
    if args.value:
        spec = spec.replace(value=value_spec(args))
    env = xp.make_env(spec)
    rows = {}
    rows["StateOracle"], oracle = learned_row(spec, env, None, name=xp.ORACLE)
    # the floor a learned row must clear: on the cart-pole, random pushes already keep the pole
    # up for a third of the 50 steps from the protocol's starts
    rows["random actions"], _ = learned_row(spec, env, None, name=xp.RANDOM)
    ds = xp.make_dataset(spec, env)
    quick = args.quick
    learned = {"MLP (state)": dict(name="MLP", observation="state", epochs=5 if quick else None),
               "FrameAE (pixels)": dict(name="FrameAE", epochs=1 if quick else None,
                                        dynamics_epochs=2 if quick else None)}  # fmt: skip
    for label, model in learned.items():
        rows[label], _ = learned_row(spec, env, ds, **model)
        if "with_value" in rows[label]:
            rows[label + " + value"] = rows[label].pop("with_value")
    if not args.no_e2c:  # the paper's model on the paper's latent quadratic cost
        e2c = spec.replace(protocol={"objective": "quadratic"})
        rows["E2C (pixels, quadratic)"], _ = learned_row(e2c, env, ds, name="E2C",
                                                         epochs=1 if quick else None)  # fmt: skip
    protocol = xp.resolve_protocol(spec, env)
    env.close()
    return rows, oracle, protocol


def pendulum_table(args, n_data, steps, n_starts, out):
    """The pendulum swing-up table (issues 8, 9); returns its summary rows."""
    summary = []
    rows, oracle, protocol = run_task("ccmbrl/PixelPendulum-v1", 0.1, n_data, steps, n_starts, args)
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
    rows, _, _ = run_task("ccmbrl/PixelCartPole-v1", None, n_data, steps, n_starts,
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
def episode_row(label, spec, env, ds, rows, **model):
    """One row of an episode-return table (and, where the spec has a value, its twin, labelled
    ``label + " + value"``) into ``rows``, with the per-episode returns printed; returns the
    model."""
    row, m = learned_row(spec, env, ds, **model)
    twin = row.pop("with_value", None)
    for name, r in ((label, row), (label + " + value", twin)):
        if r is None:
            continue
        r["ret"], r["ret_std"], r["returns"] = r["return"], r["return_std"], r["return_per_start"]
        fit = r.get("value_fit")
        extra = (
            ""
            if fit is None
            else (
                f" (value fit {r['value_s']:.0f} s, V on the data {fit['value_min']:.1f} … "
                f"{fit['value_max']:.1f})"
            )
        )
        print(f"    {name}: returns {[round(x, 1) for x in r['returns']]}, "
              f"{r['eval_s']:.0f} s{extra}", flush=True)  # fmt: skip
        rows[name] = r
    return m


def run_episode_task(key, args):
    """Random / state MLP / FrameAE on one env's own episode return; the gain fraction."""
    n_data = 1_000 if args.quick else args.transitions
    n_ep = 1 if args.quick else args.episodes
    max_steps = 30 if args.quick else None
    spec = base_spec(EPISODE_ENVS[key], xp.EPISODES, n_data, max_steps, n_ep, args,
                     horizon=args.horizon)  # fmt: skip
    # Gymnasium's own starts of the episodes are seeded with --seed, as the random actions
    spec = spec.replace(protocol={"seed": None},
                        data={"held_out": 400 if args.quick else 2_000,
                              "held_out_seed": args.seed + 10_000})  # fmt: skip
    env = xp.make_env(spec)
    base, task = base_env_id(env), get_task(env)
    horizon = resolve_horizon(env, args.horizon)

    t = time.perf_counter()
    ds = xp.make_dataset(spec, env)  # uniform states: covers MountainCar's flag
    collect_s = time.perf_counter() - t
    term = float(torch.as_tensor(ds.terminated).float().mean())
    data_facts = dict(transitions=n_data, collect_s=collect_s, terminated_frac=term,
                      reward_mean=float(torch.as_tensor(ds.reward).float().mean()))  # fmt: skip
    print(f"\n{base} from pixels ({EPISODE_ENVS[key]}): {n_data} uniform transitions "
          f"(terminal {data_facts['terminated_frac']:.1%}), {n_ep} episodes from Gymnasium's "
          f"starts, {DEFAULT_PLANNER} H = {horizon}", flush=True)  # fmt: skip
    if args.value:  # a quick smoke run fits a short value
        spec = spec.replace(value=value_spec(args))
    rows = {}
    episode_row("random actions", spec, env, None, rows, name=xp.RANDOM)
    probe, probe_lin = {}, {}
    quick = dict(epochs=1, dynamics_epochs=2) if args.quick else {}
    if "state" in args.rows:  # on Gymnasium's state observation; the task's known reward if any
        episode_row("MLP (state)", spec, env, ds, rows, name="MLP",
                    observation="features", epochs=5 if args.quick else None)  # fmt: skip
        for name in ("MLP (state)", "MLP (state) + value"):
            if name in rows:
                rows[name]["model_kwargs"] = MLP.task_defaults(task)
    if "pixel" in args.rows:  # the task's defaults, --frame-ae-kwargs over them
        fae = episode_row("FrameAE (pixels)", spec, env, ds, rows,
                          name="FrameAE", kwargs=args.frame_ae_kwargs, **quick)  # fmt: skip
        for name in ("FrameAE (pixels)", "FrameAE (pixels) + value"):
            if name in rows:
                rows[name]["model_kwargs"] = {**FrameAE.task_defaults(task),
                                              **args.frame_ae_kwargs}  # fmt: skip
        # does the latent hold the state? held-out probe on fresh uniform frames
        r2 = xp.probe(fae, xp.make_dataset(spec, env, split="held_out"))
        probe, probe_lin = r2["quadratic"], r2["linear"]
    env.close()
    return episode_table(key, base, horizon, n_ep, data_facts, rows, probe, probe_lin)


def episode_table(key, base, horizon, n_ep, data_facts, rows, probe, probe_lin):
    """Print and return one episode-return table and its summary row."""
    nan = {"ret": float("nan")}
    r0, rs, rp = (rows.get(k, nan)["ret"]
                  for k in ("random actions", "MLP (state)", "FrameAE (pixels)"))  # fmt: skip
    gain = (rp - r0) / (rs - r0) if abs(rs - r0) > 1e-9 else float("nan")
    rsv, rpv = (rows.get(k, nan)["ret"]
                for k in ("MLP (state) + value", "FrameAE (pixels) + value"))  # fmt: skip
    gain_value = (rpv - r0) / (rsv - r0) if abs(rsv - r0) > 1e-9 else float("nan")
    print(f"  {'model':26s} {'return':>17s}  {'length':>7s}  {'ms/action':>9s}  train")
    table = []
    for name, r in rows.items():
        table.append(dict(model=name, ret=r["ret"], ret_std=r["ret_std"], returns=r["returns"],
                          lengths=r["lengths"], ms_per_step=r["ms_per_step"],
                          train_s=r["train_s"], eval_s=r["eval_s"],
                          model_kwargs=r.get("model_kwargs"), value_s=r.get("value_s"),
                          value_fit=r.get("value_fit")))  # fmt: skip
        print(f"  {name:26s} {r['ret']:8.1f} ± {r['ret_std']:6.1f}  {np.mean(r['lengths']):7.0f}"
              f"  {r['ms_per_step']:9.1f}  {r['train_s']:5.0f} s")  # fmt: skip
    print(f"  gain fraction (pixel − random) / (state − random): {gain:.3f}")
    if not np.isnan(rpv) or not np.isnan(rsv):
        print(f"  the same with a terminal value on both: {gain_value:.3f}")
    if probe:
        print("  FrameAE latent probe R² (quadratic / linear): " + ", ".join(
            f"{k} {probe[k]:.3f} / {probe_lin[k]:.3f}" for k in probe))  # fmt: skip
    result = dict(env_id=EPISODE_ENVS[key], base_id=base, horizon=horizon, episodes=n_ep,
                  data=data_facts, rows=table, gain_fraction=gain,
                  gain_fraction_value=gain_value, probe_r2=probe,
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
                        help="planning horizon of every row (default: the task's)")
    parser.add_argument("--env-kwargs", type=json.loads, default={},
                        help="gym.make keyword arguments of every pixel env, as JSON (e.g. "
                             "'{\"frames\": 5}' with --frame-ae-kwargs "
                             "'{\"velocity_frames\": 5}')")
    parser.add_argument("--rows", default="state,pixel",
                        help="learned rows of the episode envs (random actions always run)")
    parser.add_argument("--value", action="store_true",
                        help="score every learned row a second time with a terminal value "
                             "fitted on the same data (ccmbrl.planning.fit_value)")
    parser.add_argument("--value-kwargs", type=json.loads, default={},
                        help='fit_value arguments of --value, as JSON (e.g. \'{"head": "max_q"}\')')
    # fmt: on
    args = parser.parse_args()
    envs = [e.strip() for e in args.envs.split(",") if e.strip()]
    unknown = sorted(set(envs) - set(PROTOCOL_ENVS) - set(EPISODE_ENVS))
    if unknown or not envs:
        parser.error(f"--envs {args.envs!r}: unknown {unknown}; choose from {all_envs}")
    args.rows = {r.strip() for r in args.rows.split(",") if r.strip()}
    if args.rows - {"state", "pixel"}:
        parser.error(f"--rows {sorted(args.rows)}: use state, pixel or both")
    for flag in ("frame_ae_kwargs", "env_kwargs", "value_kwargs"):
        if not isinstance(getattr(args, flag), dict):
            name = "--" + flag.replace("_", "-")
            parser.error(f"{name} {getattr(args, flag)!r} must be a JSON object")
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
    if args.env_kwargs:
        command += f" --env-kwargs '{json.dumps(args.env_kwargs)}'"
    if args.horizon:
        command += f" --horizon {args.horizon}"
    if args.value:
        command += " --value"
    if args.value_kwargs:
        command += f" --value-kwargs '{json.dumps(args.value_kwargs)}'"
    if any(k in EPISODE_ENVS for k in envs):
        command += f" --transitions {args.transitions} --episodes {args.episodes}"
        if args.frame_ae_kwargs:
            command += f" --frame-ae-kwargs '{json.dumps(args.frame_ae_kwargs)}'"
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
    tag = "".join(
        f"_{k}{v}" for k, v in sorted({**args.env_kwargs, **args.frame_ae_kwargs}.items())
    )
    tag += f"_h{args.horizon}" if args.horizon else ""
    tag += "" if args.rows == {"state", "pixel"} else "_" + "_".join(sorted(args.rows))
    tag += "_value" if args.value else ""
    tag += "".join(f"_{k}{v}" for k, v in sorted(args.value_kwargs.items())) if args.value else ""
    tag = "".join(c for c in tag if c.isalnum() or c in "_.")  # a file name
    if protocol_tables:  # the default run writes control.json; a variant its own file
        topic = "control" + (f"_h{args.horizon}" if args.horizon else "")
        topic += "_value" if args.value else ""
        topic += "".join(f"_{k}{v}" for k, v in sorted(args.value_kwargs.items()))
    else:
        topic = "control_" + "_".join(envs).replace("-", "_") + tag
    print(f"wrote {write_result(topic, out)}")


if __name__ == "__main__":
    main()
