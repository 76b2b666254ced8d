"""The main job on an embedded default: swing the pendulum up from pixels, next to the oracle.

``ccmbrl demo`` (= ``make demo``) collects 15,000 uniform transitions of
``ccmbrl/PixelPendulum-v1`` at dt = 0.1, trains the default pixel model (:class:`FrameAE`) with
its recipe, refits its latent dynamics a second time with the controllability regulariser
(β > 0: the decoupled recipe makes that a seconds-long refit on the same encoder), trains the
state model (:class:`MLP`) on the same transitions' true states, and drives the real pendulum with
each of them and with the :class:`StateOracle` through the same planner and evaluator on the PCC
swing-up starts. It prints time-in-goal (also as a fraction of the physical limit), writes a
filmstrip and a GIF of the pixel model swinging the pendulum up, and TensorBoard runs.
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from ccmbrl._atomic import atomic_path, atomic_write_text
from ccmbrl.data import TransitionDataset, collect
from ccmbrl.evaluation.probes import ProbeCallback
from ccmbrl.losses import ControllabilityLoss
from ccmbrl.models import MLP, FrameAE
from ccmbrl.oracle import swingup_limit
from ccmbrl.planning import RewardObjective, StateOracle, make_planner, resolve_horizon
from ccmbrl.recipes import train_model
from ccmbrl.tasks import get_task

__all__ = ["DemoConfig", "run_demo"]


@dataclass
class DemoConfig:
    """Options of :func:`run_demo` (the defaults are the embedded main job).

    :param env_id: the pixel env
    :param dt: its time step
    :param n_train: uniform transitions to train on
    :param beta: the controllability weight of the β > 0 row
    :param n_starts: swing-up start states
    :param steps: control steps per start (50 = 5 s)
    :param planner: the planner (``MPCAgent``'s default)
    :param seed: seed of data, models and planner
    :param epochs: pixel-model epochs (``None``: its recipe)
    :param dynamics_epochs: latent-dynamics epochs (``None``: its recipe)
    :param state_epochs: state-model epochs (``None``: its recipe)
    """

    env_id: str = "ccmbrl/PixelPendulum-v1"
    dt: float = 0.1
    n_train: int = 15_000
    beta: float = 1e-4
    n_starts: int = 10
    steps: int = 50
    planner: str = "icem"
    seed: int = 0
    epochs: int | None = None
    dynamics_epochs: int | None = None
    state_epochs: int | None = None

    @classmethod
    def quick(cls) -> DemoConfig:
        """A smoke-test budget (seconds, no control quality)."""
        return cls(n_train=600, n_starts=2, steps=8, epochs=1, dynamics_epochs=2, state_epochs=2)


def _controllability(model: Any, ds: TransitionDataset, latent_fn: Any) -> dict[str, float]:
    """ln det W, ln λ_min W and the reparametrisation-invariant ln det W of a pixel model."""
    if latent_fn is not None:  # the state rows: their latent is the true state, not learned
        return {}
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

    frames = render_states("Pendulum-v1", states, (96, 96))  # (T, 96, 96) uint8
    strip = np.concatenate(list(frames[::every]), axis=1)
    png, gif = out / "swingup_filmstrip.png", out / "swingup.gif"
    with atomic_path(png, suffix=".png") as tmp:
        Image.fromarray(strip).save(tmp, format="PNG")
    with atomic_path(gif, suffix=".gif") as tmp:
        images = [Image.fromarray(f) for f in frames]
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=100,
                       loop=0)  # fmt: skip
    return [png, gif]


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
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tb = str(out / "runs")
    t0 = time.perf_counter()
    say = print if verbose else (lambda *a, **k: None)
    env = gym.make(cfg.env_id, dt=cfg.dt)
    task = get_task(env)
    protocol = ev.get_protocol("pendulum-swingup")
    say(f"ccmbrl demo: {cfg.env_id} at dt = {cfg.dt}; {cfg.n_train} uniform transitions; "
        f"{cfg.planner} planner, horizon {resolve_horizon(task, dt=cfg.dt)}; "
        f"{cfg.n_starts} PCC swing-up starts × {cfg.steps} steps; results in {out}/")  # fmt: skip
    ds = collect(env, cfg.n_train, seed=cfg.seed, progress_bar=progress_bar)
    held_out = collect(env, min(2000, cfg.n_train), seed=cfg.seed + 1)

    set_threads(threads, work="fit")
    torch.manual_seed(cfg.seed)
    pixel = FrameAE.for_env(env)
    t = time.perf_counter()
    train_model(pixel, ds, seed=cfg.seed, epochs=cfg.epochs, dynamics_epochs=cfg.dynamics_epochs,
                progress_bar=progress_bar, tensorboard_log=tb, tb_log_name="FrameAE",
                callback=ProbeCallback(held_out, env=env))  # fmt: skip
    pixel_s = time.perf_counter() - t
    pixel_beta = copy.deepcopy(pixel)  # same encoder; only the latent dynamics are refitted
    t = time.perf_counter()
    pixel_beta.fit_dynamics(ds, epochs=cfg.dynamics_epochs or 60, seed=cfg.seed,
                            plugins=[ControllabilityLoss(beta=cfg.beta)], tensorboard_log=tb,
                            tb_log_name=f"FrameAE_beta{cfg.beta:g}")  # fmt: skip
    beta_s = time.perf_counter() - t
    torch.manual_seed(cfg.seed)
    state = MLP((3,), 1)
    t = time.perf_counter()
    state_ds = StateOracle(env=env).state_dataset(ds)
    train_model(state, state_ds, seed=cfg.seed, epochs=cfg.state_epochs, tensorboard_log=tb,
                tb_log_name="MLP_state")  # fmt: skip
    state_s = time.perf_counter() - t

    set_threads(threads, work="plan")
    oracle = StateOracle(env=env)
    starts = protocol.start_states(cfg.seed, cfg.n_starts)
    limit = float(np.mean(swingup_limit(oracle, starts, cfg.steps, protocol.goal_radius)))
    rows = [
        ("StateOracle (true dynamics)", oracle, ev.oracle_latent_fn(oracle), 0.0),
        ("MLP (learned, true state)", state.eval(), ev.oracle_latent_fn(oracle), state_s),
        ("FrameAE (learned, pixels), β = 0", pixel.eval(), None, pixel_s),
        (f"FrameAE (learned, pixels), β = {cfg.beta:g}", pixel_beta.eval(), None, beta_s),
    ]
    results = []
    rollouts: dict[str, Any] = {}
    for name, model, latent_fn, train_s in rows:
        planner = make_planner(cfg.planner, horizon=resolve_horizon(task, dt=cfg.dt), seed=cfg.seed)
        t = time.perf_counter()
        kw = dict(n_starts=cfg.n_starts, steps=cfg.steps, seed=cfg.seed, progress_bar=progress_bar)
        if model is oracle:  # built where every entry point builds it
            ctrl = ev.oracle_controller(env, protocol, planner, objective="return", oracle=oracle)
            res = ev.evaluate_controller(ctrl, env, protocol, **kw)
        else:
            res = ev.evaluate_control(model, env, planner, protocol, latent_fn=latent_fn,
                                      cost=RewardObjective(model), **kw)  # fmt: skip
        ms = 1000 * (time.perf_counter() - t) / (cfg.n_starts * cfg.steps)
        tig = res["time_in_goal"]
        frac = tig / limit if limit else float("nan")
        results.append(dict(model=name, time_in_goal=tig, fraction_of_limit=frac,
                            time_in_goal_per_start=res["time_in_goal_per_start"],
                            ret=res["return"], ms_per_step=ms, train_s=train_s,
                            **_controllability(model, ds, latent_fn)))  # fmt: skip
        rollouts[name] = (model, latent_fn)

    # The filmstrip: the pixel model (β = 0) from the first start, re-encoding real frames.
    start = protocol.start_states(cfg.seed, 1)[0]
    planner = make_planner(cfg.planner, horizon=resolve_horizon(task, dt=cfg.dt), seed=cfg.seed)
    ro = ev.run_mpc(pixel, env, planner, RewardObjective(pixel), start, cfg.steps)
    figures = _filmstrip(env, ro.states, out)
    env.close()

    wall = time.perf_counter() - t0
    lines = [
        f"| model | time in goal (mean ± sd over starts) | of the physical limit {limit:.2f} | "
        "ln det W (invariant) | ms/step | training s |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        sd = float(np.std(r["time_in_goal_per_start"]))
        gram = (f"{r['log_det_W']:.1f} ({r['log_det_W_invariant']:.1f})" if "log_det_W" in r
                else "—")  # fmt: skip
        lines.append(f"| {r['model']} | {r['time_in_goal']:.3f} ± {sd:.2f} | "
                     f"{r['fraction_of_limit']:.0%} | {gram} | {r['ms_per_step']:.1f} | "
                     f"{r['train_s']:.0f} |")  # fmt: skip
    summary = "\n".join(
        [
            f"# ccmbrl demo — pendulum swing-up from pixels (dt {cfg.dt})",
            "",
            *lines,
            "",
            f"Wall time of this run: {wall:.0f} s. Filmstrip: swingup_filmstrip.png, swingup.gif. "
            f"TensorBoard: tensorboard --logdir {tb}",
            "",
        ]  # fmt: skip
    )
    payload = {"config": asdict(cfg), "limit": limit, "results": results, "wall_s": wall,
               "figures": [str(p) for p in figures]}  # fmt: skip
    atomic_write_text(out / "results.json", json.dumps(payload, indent=1))
    atomic_write_text(out / "summary.md", summary)
    say("\n" + "\n".join(lines))
    say(f"\nwall time {wall:.0f} s; filmstrip {figures[0]}, GIF {figures[1]}; "
        f"TensorBoard: tensorboard --logdir {tb}")  # fmt: skip
    return payload
