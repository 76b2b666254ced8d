"""The main job on an embedded default: swing the pendulum up from pixels, next to the oracle.

``ccmbrl demo`` (= ``make demo``) collects 15,000 uniform transitions of
``ccmbrl/PixelPendulum-v1`` at dt = 0.1, trains the default pixel model (:class:`FrameAE`) with
its recipe, refits its latent dynamics a second time with the controllability regulariser
(β > 0: the decoupled recipe makes that a seconds-long refit on the same encoder), trains the
state model (:class:`MLP`) on the same transitions' true states, and drives the real pendulum with
each of them and with the :class:`StateOracle` through the same planner and evaluator on the PCC
swing-up starts. It prints time-in-goal (also as a fraction of the physical limit), writes a
filmstrip and a GIF of the pixel model swinging the pendulum up, and TensorBoard runs.

``ccmbrl demo --env ID`` runs the same job on another pixel env (:meth:`DemoConfig.for_env`): its
protocol is the one its env record names (:func:`ccmbrl.evaluation.default_protocol`;
Gymnasium's own episode starts, scored by return, for an env whose record names none), its
horizon from its task (:func:`ccmbrl.planning.resolve_horizon`); the oracle row becomes random
actions where no ``StateOracle`` exists, and the state model sees
:func:`~ccmbrl.evaluation.state_features`.
Every row is built with the steps of :mod:`ccmbrl.experiment`.
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from ccmbrl import experiment as xp
from ccmbrl._atomic import atomic_path, atomic_write_text
from ccmbrl.data import TransitionDataset
from ccmbrl.envs import base_env_id
from ccmbrl.evaluation.probes import ProbeCallback
from ccmbrl.oracle import swingup_limit
from ccmbrl.planning import StateOracle, resolve_horizon

__all__ = ["DemoConfig", "run_demo"]

#: The embedded main job's env.
DEMO_ENV = "ccmbrl/PixelPendulum-v1"


@dataclass
class DemoConfig:
    """Options of :func:`run_demo` (the defaults are the embedded main job).

    :param env_id: the pixel env
    :param dt: its time step (``None``: the env's own)
    :param n_train: uniform transitions to train on
    :param beta: the controllability weight of the β > 0 row
    :param n_starts: swing-up start states (``None``: the protocol's)
    :param steps: control steps per start (50 = 5 s; ``None``: the protocol's)
    :param planner: the planner (``MPCAgent``'s default)
    :param seed: seed of data, models and planner
    :param epochs: pixel-model epochs (``None``: its recipe)
    :param dynamics_epochs: latent-dynamics epochs (``None``: its recipe)
    :param state_epochs: state-model epochs (``None``: its recipe)
    :param protocol: the evaluation protocol (``None``: the env's,
        :func:`ccmbrl.evaluation.default_protocol`)
    """

    env_id: str = DEMO_ENV
    dt: float | None = 0.1
    n_train: int = 15_000
    beta: float = 1e-4
    n_starts: int | None = 10
    steps: int | None = 50
    planner: str = "icem"
    seed: int = 0
    epochs: int | None = None
    dynamics_epochs: int | None = None
    state_epochs: int | None = None
    protocol: str | None = None

    @classmethod
    def quick(cls, env_id: str = DEMO_ENV) -> DemoConfig:
        """A smoke-test budget (seconds, no control quality).

        :param env_id: the pixel env
        :return: the config
        """
        return replace(cls.for_env(env_id), n_train=600, n_starts=2, steps=8, epochs=1,
                       dynamics_epochs=2, state_epochs=2)  # fmt: skip

    @classmethod
    def for_env(cls, env_id: str) -> DemoConfig:
        """The main job on ``env_id``: the defaults for the pendulum; for another env its own
        time step and its protocol's start count and length.

        :param env_id: the pixel env
        :return: the config
        """
        if env_id == DEMO_ENV:
            return cls()
        return cls(env_id=env_id, dt=None, n_starts=None, steps=None)

    def spec(self) -> xp.ExperimentSpec:
        """The experiment of the pixel row (β = 0); the other rows change its model.

        :return: the spec
        """
        return xp.ExperimentSpec(
            env=xp.EnvSpec(self.env_id, {} if self.dt is None else {"dt": self.dt}),
            data=xp.DataSpec(n=self.n_train, held_out=min(2000, self.n_train)),
            model=xp.ModelSpec("FrameAE", epochs=self.epochs, dynamics_epochs=self.dynamics_epochs),
            planner=xp.PlannerSpec(self.planner),
            protocol=xp.ProtocolSpec(self.protocol, self.n_starts, self.steps, objective="return"),
            seeds=[self.seed],
        )


def _controllability(model: Any, ds: TransitionDataset) -> dict[str, float]:
    """ln det W, ln λ_min W and the reparametrisation-invariant ln det W of a pixel model."""
    from ccmbrl import evaluation as ev
    from ccmbrl.control import invariant_log_det_gramian

    c = ev.model_controllability(model, ds, max_samples=2048)
    with torch.no_grad():
        z = model.encode(ds.obs[:2048]).mean
    c["log_det_W_invariant"] = float(invariant_log_det_gramian(c["log_det_W"], z))
    return c


def _filmstrip(env: gym.Env, states: np.ndarray, out: Path, every: int = 3) -> list[Path]:
    """A PNG strip (every ``every``-th step) and a GIF of a closed-loop run, from its states."""
    from PIL import Image

    from ccmbrl.envs import render_states

    frames = render_states(base_env_id(env), states, (96, 96))  # (T, 96, 96) uint8
    strip = np.concatenate(list(frames[::every]), axis=1)
    png, gif = out / "swingup_filmstrip.png", out / "swingup.gif"
    with atomic_path(png, suffix=".png") as tmp:
        Image.fromarray(strip).save(tmp, format="PNG")
    with atomic_path(gif, suffix=".gif") as tmp:
        images = [Image.fromarray(f) for f in frames]
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=100,
                       loop=0)  # fmt: skip
    return [png, gif]


def _oracle(env: gym.Env) -> StateOracle | None:
    """The env's ``StateOracle``, or ``None`` where the true dynamics are not written in torch."""
    try:
        return StateOracle(env=env)
    except ValueError:
        return None


def _limit(oracle: StateOracle | None, protocol: Any, spec: xp.ExperimentSpec) -> float | None:
    """The mean physical limit of time-in-goal over the starts, where it is known (the
    pendulum's swing-up: :func:`ccmbrl.oracle.swingup_limit`)."""
    if oracle is None or protocol is None:
        return None
    p = spec.protocol
    try:
        starts = protocol.start_states(spec.seed, p.n_starts)
        return float(np.mean(swingup_limit(oracle, starts, p.steps or protocol.steps,
                                           protocol.goal_radius)))  # fmt: skip
    except ValueError:  # a limit it cannot compute for this env
        return None


def _rows(cfg: DemoConfig, base: xp.ExperimentSpec, oracle: Any) -> list[tuple[str, Any]]:
    """The rows' labels and specs: the oracle (or random actions), the state model, the pixel
    model at β = 0 and at β = ``cfg.beta``."""
    state = "state" if oracle is not None else "features"
    return [
        ("StateOracle (true dynamics)" if oracle is not None else "random actions",
         base.replace(model=xp.ModelSpec(xp.ORACLE if oracle is not None else xp.RANDOM))),
        ("MLP (learned, true state)",
         base.replace(model=xp.ModelSpec("MLP", observation=state, epochs=cfg.state_epochs))),
        ("FrameAE (learned, pixels), β = 0", base),
        (f"FrameAE (learned, pixels), β = {cfg.beta:g}",
         base.replace(controllability=xp.ControllabilitySpec(cfg.beta))),
    ]  # fmt: skip


def run_demo(
    out: str | Path = "demo_out",
    config: DemoConfig | None = None,
    *,
    progress_bar: bool = True,
    verbose: bool = True,
    threads: int | str = "auto",
) -> dict[str, Any]:
    """Run the main job; see the module docstring.

    :param out: output folder (results.json, summary.md, filmstrip, GIF, TensorBoard runs)
    :param config: options (default :class:`DemoConfig`)
    :param progress_bar: show progress bars
    :param verbose: print the table
    :param threads: torch threads (``"auto"``: :mod:`ccmbrl.threads`' policy for training, and
        one thread for planning)
    :return: the results (also written to ``out/results.json``)
    """
    from ccmbrl import evaluation as ev
    from ccmbrl.threads import set_threads

    cfg = config or DemoConfig()
    spec = cfg.spec()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tb = str(out / "runs")
    t0 = time.perf_counter()
    say = print if verbose else (lambda *a, **k: None)
    env = xp.make_env(spec)
    protocol = xp.resolve_protocol(spec, env)
    p_name = xp.EPISODES if protocol is None else protocol.name
    horizon = resolve_horizon(env, spec.planner.horizon)
    n_starts = cfg.n_starts or (xp.DEFAULT_EPISODES if protocol is None else protocol.n_starts)
    steps = cfg.steps or (None if protocol is None else protocol.steps)
    at_dt = "" if cfg.dt is None else f" at dt = {cfg.dt}"
    say(f"ccmbrl demo: {cfg.env_id}{at_dt}; {cfg.n_train} uniform transitions; "
        f"{cfg.planner} planner, horizon {horizon}; {n_starts} {p_name} starts × "
        f"{steps or 'full'} steps; results in {out}/")  # fmt: skip
    ds = xp.make_dataset(spec, env, progress_bar=progress_bar)
    held_out = xp.make_dataset(spec, env, split="held_out")
    oracle = _oracle(env)
    rows = _rows(cfg, spec, oracle)

    set_threads(threads, work="fit")
    models: dict[str, Any] = {}
    train_s: dict[str, float] = {}
    pixel_label, beta_label = rows[2][0], rows[3][0]
    pixel = xp.build_model(spec, env)
    t = time.perf_counter()
    xp.train(spec, pixel, ds, progress_bar=progress_bar, tensorboard_log=tb,
             tb_log_name="FrameAE", callback=ProbeCallback(held_out, env=env))  # fmt: skip
    train_s[pixel_label] = time.perf_counter() - t
    models[pixel_label] = pixel
    pixel_beta = copy.deepcopy(pixel)  # same encoder; only the latent dynamics are refitted
    t = time.perf_counter()
    xp.refit_dynamics(rows[3][1], pixel_beta, ds, tensorboard_log=tb,
                      tb_log_name=f"FrameAE_beta{cfg.beta:g}")  # fmt: skip
    train_s[beta_label] = time.perf_counter() - t
    models[beta_label] = pixel_beta
    state_label, state_spec = rows[1]
    state = xp.build_model(state_spec, env)
    t = time.perf_counter()
    xp.train(state_spec, state, xp.model_dataset(state_spec, ds, env), tensorboard_log=tb,
             tb_log_name="MLP_state")  # fmt: skip
    train_s[state_label] = time.perf_counter() - t
    models[state_label] = state
    models[rows[0][0]] = oracle  # None for random actions
    train_s[rows[0][0]] = 0.0

    set_threads(threads, work="plan")
    limit = _limit(oracle, protocol, spec)
    results = []
    for name, row_spec in rows:
        model = models[name]
        if model is not None and not isinstance(model, StateOracle):
            model.eval()
        res = xp.score(row_spec, model, env, progress_bar=progress_bar)
        row = dict(model=name, ret=res["return"], ms_per_step=res["ms_per_action"],
                   train_s=train_s[name])  # fmt: skip
        if protocol is not None:
            tig = res["time_in_goal"]
            row.update(time_in_goal=tig, time_in_goal_per_start=res["time_in_goal_per_start"])
            if limit is not None:
                row["fraction_of_limit"] = tig / limit if limit else float("nan")
        else:
            row.update(return_per_start=res["return_per_start"], lengths=res["lengths"])
        if name in (pixel_label, beta_label):
            row.update(_controllability(model, ds))
        results.append(row)

    # The filmstrip: the pixel model (β = 0) from the first start, re-encoding real frames.
    controller = xp.make_controller(spec, pixel, env)
    if protocol is not None:
        start = protocol.start_states(cfg.seed, 1)[0]
    else:  # Gymnasium's own first start
        start = env.reset(seed=cfg.seed)[1]["state"]
    ro = ev.run_episode(controller, env, start, steps or 200)
    figures = _filmstrip(env, ro.states, out)
    env.close()

    wall = time.perf_counter() - t0
    lines = _table(results, protocol is not None, limit)
    title = f"# ccmbrl demo — {cfg.env_id} from pixels, {p_name}"
    summary = "\n".join(
        [
            f"{title}{at_dt}",
            "",
            *lines,
            "",
            f"Wall time of this run: {wall:.0f} s. Filmstrip: swingup_filmstrip.png, swingup.gif. "
            f"TensorBoard: tensorboard --logdir {tb}",
            "",
        ]  # fmt: skip
    )
    payload = {"config": asdict(cfg), "protocol": p_name, "horizon": horizon, "limit": limit,
               "results": results, "wall_s": wall, "spec": spec.to_dict(),
               "figures": [str(p) for p in figures]}  # fmt: skip
    atomic_write_text(out / "results.json", json.dumps(payload, indent=1))
    atomic_write_text(out / "summary.md", summary)
    say("\n" + "\n".join(lines))
    say(f"\nwall time {wall:.0f} s; filmstrip {figures[0]}, GIF {figures[1]}; "
        f"TensorBoard: tensorboard --logdir {tb}")  # fmt: skip
    return payload


def _table(results: list[dict[str, Any]], goal: bool, limit: float | None) -> list[str]:
    """The printed table: time-in-goal under a protocol, the return under episodes."""
    if goal:
        of = (f"of the physical limit {limit:.2f}" if limit is not None
              else f"of {results[0]['model']}")  # fmt: skip
        head = f"| model | time in goal (mean ± sd over starts) | {of} | "
    else:
        head = "| model | return (mean ± sd over episodes) | "
    lines = [head + "ln det W (invariant) | ms/step | training s |",
             "|---|---|" + ("---|" if goal else "") + "---|---|---|"]  # fmt: skip
    reference = results[0].get("time_in_goal") or 0.0
    for r in results:
        gram = (f"{r['log_det_W']:.1f} ({r['log_det_W_invariant']:.1f})" if "log_det_W" in r
                else "—")  # fmt: skip
        if goal:
            sd = float(np.std(r["time_in_goal_per_start"]))
            frac = r.get("fraction_of_limit")
            if frac is None:  # no physical limit: a fraction of the first row (the oracle)
                frac = r["time_in_goal"] / reference if reference else float("nan")
            score = f"{r['time_in_goal']:.3f} ± {sd:.2f} | {frac:.0%}"
        else:
            score = f"{r['ret']:.1f} ± {float(np.std(r['return_per_start'])):.1f}"
        lines.append(f"| {r['model']} | {score} | {gram} | {r['ms_per_step']:.1f} | "
                     f"{r['train_s']:.0f} |")  # fmt: skip
    return lines
