"""Compare MPCAgent with Stable-Baselines3's model-free agents on one env and one budget.

The env is a pixel env (``ccmbrl/PixelPendulum-v1``: MPC learns the agent's default pixel model,
SB3 agents use ``CnnPolicy``) or a plain state env (``Pendulum-v1``: MPC learns an MLP world
model with a reward head, SB3 agents use ``MlpPolicy``).

Every agent trains for the same number of env steps into one ``tensorboard_log`` root (run folders
``MPC_<N>``, ``PPO_<N>``, ``SAC_<N>`` / ``DQN_<N>``, and ``SAC-state_<N>`` / ``DQN-state_<N>``
for the reference agent on the true state), so ``tensorboard --logdir runs`` overlays their
``rollout/ep_rew_mean`` curves. Each is then evaluated with SB3's ``evaluate_policy`` on the same
start states; with ``eval_freq`` also every ``eval_freq`` env steps during training (from those
starts, through a copy of the policy, logged as ``eval/mean_reward``), which gives the
evaluation return against env steps and against training seconds.
"""

from __future__ import annotations

import copy
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.vec_env import VecEnv

import ccmbrl  # noqa: F401  (registers the ccmbrl/ env ids)
from ccmbrl._atomic import atomic_open, atomic_path
from ccmbrl._compare_agents import _make_agent  # the contenders (tests build one directly)
from ccmbrl.envs import base_env_id, find_pixel_wrapper

__all__ = [
    "ALGOS",
    "ComparisonResult",
    "compare",
    "default_algos",
    "parse_algo_timesteps",
    "plot_eval_curves",
    "plot_runs",
    "read_curves",
    "summarise_seeds",
]

#: Every name ``compare`` accepts. ``*-state`` agents see the base env's true state (MlpPolicy).
ALGOS = ("MPC", "PPO", "SAC", "DQN", "PPO-state", "SAC-state", "DQN-state")


def _is_pixel_env(env: gym.Env) -> bool:
    """Whether ``env`` observes pixels: a ccmbrl pixel view of a base env (it wraps a
    :class:`~ccmbrl.envs.PixelObservation`), or any env whose observations are SB3 images."""
    try:
        find_pixel_wrapper(env)
    except TypeError:
        return is_image_space(env.observation_space)
    return True


def default_algos(env_id: str) -> tuple[str, ...]:
    """The default line-up for an env: MPC, PPO, SAC (DQN for Discrete actions), plus a state agent
    on pixel envs.

    :param env_id: a pixel env id, e.g. ``"ccmbrl/PixelPendulum-v1"``, or a state env id, e.g.
        ``"Pendulum-v1"``
    :return: algorithm names
    """
    env = gym.make(env_id)
    try:
        discrete = isinstance(env.action_space, gym.spaces.Discrete)
        pixel = _is_pixel_env(env)
    finally:
        env.close()
    if not pixel:
        return ("MPC", "PPO", "DQN") if discrete else ("MPC", "PPO", "SAC")
    return ("MPC", "PPO", "DQN", "DQN-state") if discrete else ("MPC", "PPO", "SAC", "SAC-state")


@dataclass
class ComparisonResult:
    """Evaluation returns of every agent of one comparison.

    :param env_id: the env (pixel or state)
    :param total_timesteps: env steps each agent trained for (unless a row's ``timesteps`` says
        otherwise)
    :param rows: one dict per agent: ``algo``, ``observations`` (``"pixels"``/``"state"``),
        ``timesteps``, ``mean_return``, ``std_return``, ``returns`` (one per episode),
        ``n_eval_episodes``, ``train_seconds``, ``eval_seconds``, ``run_dir``, and with
        ``eval_freq`` a ``curve``: one dict per evaluation during training and the final one
        (``timesteps``, ``train_seconds``, ``eval_seconds``, ``mean_return``, ``std_return``,
        ``returns``)
    :param tensorboard_log: the shared log root (``None``: none written)
    """

    env_id: str
    total_timesteps: int
    rows: list[dict[str, Any]] = field(default_factory=list)
    tensorboard_log: str | None = None

    def to_markdown(self) -> str:
        """The table as markdown (mean ± std of the evaluation return over episodes)."""
        lines = [
            f"{self.env_id}, {self.total_timesteps} env steps per agent",
            "",
            "| agent | observations | env steps | eval return (mean ± std) | episodes "
            "| train time (s) | eval time (s) |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in self.rows:
            ret = f"{r['mean_return']:.1f} ± {r['std_return']:.1f}"
            steps = r.get("timesteps", self.total_timesteps)
            eval_s = r.get("eval_seconds")
            eval_txt = "" if eval_s is None else f"{eval_s:.0f}"
            lines.append(
                f"| {r['algo']} | {r['observations']} | {steps} | {ret} | {r['n_eval_episodes']} "
                f"| {r['train_seconds']:.0f} | {eval_txt} |"
            )
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.to_markdown()

    def save(self, path: str | os.PathLike) -> None:
        """Write the result as JSON, atomically (temporary file, then rename).

        :param path: output file
        """
        path = os.fspath(path)
        folder = os.path.dirname(os.path.abspath(path))
        os.makedirs(folder, exist_ok=True)
        payload = {
            "env_id": self.env_id,
            "total_timesteps": self.total_timesteps,
            "tensorboard_log": self.tensorboard_log,
            "rows": self.rows,
        }
        with atomic_open(path) as f:
            json.dump(payload, f, indent=2)

    @classmethod
    def load(cls, path: str | os.PathLike) -> ComparisonResult:
        """Read a result written by :meth:`save` (plain JSON; nothing in it is executed).

        :param path: a ``compare.json``
        :return: the result
        """
        path = os.fspath(path)
        try:
            with open(path) as f:
                payload = json.load(f)
        except json.JSONDecodeError as err:
            raise ValueError(f"{path!r} is not JSON ({err}): pass a compare.json") from None
        missing = {"env_id", "total_timesteps", "rows"} - set(payload)
        if missing:
            raise ValueError(
                f"{path!r} lacks {sorted(missing)}: pass a file that ComparisonResult.save wrote"
            )
        return cls(
            payload["env_id"],
            int(payload["total_timesteps"]),
            rows=list(payload["rows"]),
            tensorboard_log=payload.get("tensorboard_log"),
        )


def _evaluate_from(
    policy: Any, eval_env: VecEnv, eval_seed: int, n_eval_episodes: int
) -> tuple[list[float], float]:
    """SB3's ``evaluate_policy`` (deterministic actions) from the start states ``eval_seed`` gives;
    returns the episode returns and the seconds it took."""
    start = time.perf_counter()
    eval_env.seed(eval_seed)
    returns, _ = evaluate_policy(
        policy,
        eval_env,
        n_eval_episodes=n_eval_episodes,
        deterministic=True,
        return_episode_rewards=True,
    )
    return [float(r) for r in returns], time.perf_counter() - start


class _EvalCurve(BaseCallback):
    """Every ``eval_freq`` env steps, SB3's ``evaluate_policy`` from the final evaluation's start
    states, logged as ``eval/mean_reward`` and kept in :attr:`curve` with the training seconds spent
    so far *without* these evaluations; :meth:`evaluate` adds the final evaluation after ``learn``
    as the last point. Not SB3's ``EvalCallback``: that one keeps the episode
    returns only by writing an ``.npz``, reseeds nothing (each point would start elsewhere), and its
    evaluations count in the wall clock, where an MPC agent's planning episodes cost seconds each
    and a policy's milliseconds, so a wall-time axis would compare evaluating, not training."""

    def __init__(
        self, eval_env: VecEnv, eval_seed: int, eval_freq: int, n_eval_episodes: int, until: int
    ):
        super().__init__()
        self.eval_env, self.eval_seed = eval_env, int(eval_seed)
        self.eval_freq, self.n_eval_episodes = int(eval_freq), int(n_eval_episodes)
        self.until = int(until)
        self.curve: list[dict[str, Any]] = []
        self.eval_seconds = 0.0
        self._start = 0.0

    def _on_training_start(self) -> None:
        self._start = time.perf_counter()

    def _on_step(self) -> bool:
        # the step that ends the budget is left to the final evaluation after learn: SB3's
        # off-policy agents take their last gradient steps after this callback
        if self.n_calls % self.eval_freq == 0 and self.num_timesteps < self.until:
            trained = time.perf_counter() - self._start - self.eval_seconds
            # a copy of the policy acts: an MPC agent's own planner would restart its generator
            # and forget its warm starts at the evaluation's episode starts, so the training after
            # an evaluation would differ from the same seed's run without one
            self.evaluate(copy.deepcopy(self.model.policy), trained)
        return True

    def evaluate(self, policy: Any, trained: float) -> dict[str, Any]:
        """Evaluate ``policy``, add the point to :attr:`curve` and to the logger; return it."""
        returns, seconds = _evaluate_from(
            policy, self.eval_env, self.eval_seed, self.n_eval_episodes
        )
        self.eval_seconds += seconds
        point = {
            "timesteps": int(self.model.num_timesteps),
            "train_seconds": float(trained),
            "eval_seconds": float(seconds),
            "mean_return": float(np.mean(returns)),
            "std_return": float(np.std(returns)),
            "returns": returns,
        }
        self.curve.append(point)
        self.logger.record("eval/mean_reward", point["mean_return"])
        self.logger.record("eval/train_seconds", point["train_seconds"])
        self.logger.dump(point["timesteps"])
        return point


def compare(
    env_id: str = "ccmbrl/PixelPendulum-v1",
    total_timesteps: int = 20_000,
    *,
    algos: Sequence[str] | None = None,
    algo_timesteps: dict[str, int] | None = None,
    tensorboard_log: str | None = "runs",
    seed: int = 0,
    n_eval_episodes: int = 5,
    eval_freq: int | None = None,
    mpc_kwargs: dict[str, Any] | None = None,
    sb3_kwargs: dict[str, dict[str, Any]] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    device: str = "auto",
    verbose: int = 0,
    progress_bar: bool = False,
    print_table: bool = True,
) -> ComparisonResult:
    """Train MPCAgent and SB3 agents for the same env-step budget and evaluate them.

    :param env_id: a pixel env id (``ccmbrl/PixelPendulum-v1``, ``ccmbrl/PixelCartPole-v1``, …):
        MPC learns the agent's default pixel model (``MPCAgent("auto", env)``) and SB3 agents use
        ``CnnPolicy``; or a state env id (``Pendulum-v1``,
        ``CartPole-v1``, …): MPC learns an MLP world model with a reward head and SB3 agents use
        ``MlpPolicy`` with SB3's defaults (PPO's rollout sizes excepted, see below)
    :param total_timesteps: env steps each agent trains for
    :param algos: names from :data:`ALGOS`; ``None``: :func:`default_algos` (MPC, PPO, SAC or DQN,
        and on pixel envs SAC/DQN on the true state as the reference line). ``*-state`` names
        are for pixel envs only.
    :param algo_timesteps: per-agent budgets overriding ``total_timesteps``, e.g.
        ``{"MPC": 3_000}`` to compare at unequal step counts (each row records its own)
    :param tensorboard_log: shared log root; each agent writes ``<root>/<algo>_<N>``
    :param seed: seed of every agent and of the evaluation start states
    :param n_eval_episodes: evaluation episodes per agent (deterministic actions)
    :param eval_freq: also evaluate every ``eval_freq`` env steps during training, from the same
        start states as the final evaluation (each row's ``curve``, and ``eval/mean_reward`` in
        TensorBoard), each through a copy of the policy so that training goes on as without
        them; the final evaluation, after ``learn``, is the curve's last point, and the rows'
        ``train_seconds`` leave these evaluations out. ``None``: only the final evaluation
    :param mpc_kwargs: extra ``MPCAgent`` arguments (e.g. ``dict(beta=0.5, planner="mppi")``);
        by default ``learning_starts`` and ``train_freq`` are scaled to the budget
    :param sb3_kwargs: extra arguments per SB3 agent, e.g. ``{"PPO": dict(n_steps=512)}``
    :param env_kwargs: ``gym.make`` arguments of every env, pixel and state (e.g.
        ``dict(max_episode_steps=100)``)
    :param device: torch device of every agent
    :param verbose: verbosity of every agent (1 prints SB3's logger tables)
    :param progress_bar: a progress bar per agent
    :param print_table: print the markdown table at the end
    :return: the evaluation returns (see :class:`ComparisonResult`)
    """
    if not isinstance(total_timesteps, (int, np.integer)) or total_timesteps < 2:
        raise ValueError(f"total_timesteps={total_timesteps!r} must be an integer >= 2")
    if not isinstance(n_eval_episodes, (int, np.integer)) or n_eval_episodes < 1:
        raise ValueError(f"n_eval_episodes={n_eval_episodes!r} must be an integer >= 1")
    if eval_freq is not None and (not isinstance(eval_freq, (int, np.integer)) or eval_freq < 1):
        raise ValueError(
            f"eval_freq={eval_freq!r} must be an integer >= 1 (env steps between evaluations) "
            "or None for the final evaluation only"
        )
    probe = gym.make(env_id)
    try:
        state_env_id = base_env_id(probe)
        discrete = isinstance(probe.action_space, gym.spaces.Discrete)
        pixel = _is_pixel_env(probe)
    finally:
        probe.close()
    algos = tuple(default_algos(env_id) if algos is None else algos)
    for algo in algos:
        if algo not in ALGOS:
            raise ValueError(f"unknown algo {algo!r}: choose from {ALGOS}")
        if algo.endswith("-state") and not pixel:
            raise ValueError(
                f"{algo} is the true-state reference of a pixel env, but {env_id} is already a "
                f"state env: use {algo.partition('-')[0]}"
            )
        if algo.startswith("SAC") and discrete:
            raise ValueError(
                f"{algo} needs continuous actions but {env_id} has Discrete ones: use DQN"
            )
        if algo.startswith("DQN") and not discrete:
            raise ValueError(f"{algo} needs Discrete actions but {env_id} has a Box: use SAC")
    sb3_kwargs = dict(sb3_kwargs or {})
    unknown = set(sb3_kwargs) - set(ALGOS)
    if unknown:
        raise ValueError(f"sb3_kwargs has unknown algos {sorted(unknown)}: use names from {ALGOS}")

    algo_timesteps = dict(algo_timesteps or {})
    for algo, steps in algo_timesteps.items():
        if algo not in algos:
            raise ValueError(f"algo_timesteps names {algo!r}, which is not in algos={algos}")
        if not isinstance(steps, (int, np.integer)) or steps < 2:
            raise ValueError(f"algo_timesteps[{algo!r}]={steps!r} must be an integer >= 2")

    result = ComparisonResult(env_id, int(total_timesteps), tensorboard_log=tensorboard_log)
    for algo in algos:
        steps = int(algo_timesteps.get(algo, total_timesteps))
        agent, env = _make_agent(
            algo,
            env_id,
            state_env_id,
            steps,
            seed,
            tensorboard_log,
            verbose,
            device,
            dict(mpc_kwargs or {}),
            sb3_kwargs,
            env_kwargs,
            pixel,
        )
        on_state = algo.endswith("-state")
        eval_env = make_vec_env(
            state_env_id if on_state else env_id, n_envs=1, env_kwargs=env_kwargs
        )
        eval_seed = seed + 10_000  # the same start states for every agent
        curve = (
            None
            if eval_freq is None
            else _EvalCurve(eval_env, eval_seed, int(eval_freq), int(n_eval_episodes), steps)
        )
        start = time.perf_counter()
        # log_interval=1: every agent logs at every episode end (or PPO rollout), so curves overlay
        agent.learn(
            total_timesteps=steps,
            log_interval=1,
            tb_log_name=algo,
            progress_bar=progress_bar,
            callback=curve,
        )
        train_seconds = time.perf_counter() - start - (0.0 if curve is None else curve.eval_seconds)
        if curve is not None:  # the final evaluation is the curve's last point
            last = curve.evaluate(agent, train_seconds)
            returns, eval_seconds = last["returns"], last["eval_seconds"]
        else:
            returns, eval_seconds = _evaluate_from(agent, eval_env, eval_seed, n_eval_episodes)
        result.rows.append(
            {
                "algo": algo,
                "observations": "state" if on_state or not pixel else "pixels",
                "timesteps": int(agent.num_timesteps),
                "mean_return": float(np.mean(returns)),
                "std_return": float(np.std(returns)),
                "returns": returns,
                "n_eval_episodes": int(n_eval_episodes),
                "train_seconds": float(train_seconds),
                "eval_seconds": float(eval_seconds),
                "run_dir": agent.logger.get_dir() if tensorboard_log is not None else None,
                **({} if curve is None else {"curve": curve.curve}),
            }
        )
        eval_env.close()
        env.close()
    if print_table:
        print(result.to_markdown())
    return result


def parse_algo_timesteps(items: Sequence[str]) -> dict[str, int]:
    """``["MPC=5000", ...]`` → ``{"MPC": 5000}``, for :func:`compare`'s ``algo_timesteps``.

    :param items: ``ALGO=STEPS`` strings
    :return: the per-agent budgets
    """
    out = {}
    for item in items:
        name, sep, steps = item.partition("=")
        if not sep or not steps.isdigit():
            raise ValueError(f"{item!r} is not ALGO=STEPS: write e.g. MPC=5000")
        out[name] = int(steps)
    return out


_X_AXES = ("steps", "seconds")


def _panels(x: str | Sequence[str]) -> tuple[tuple[str, ...], Any, Any]:
    """One matplotlib panel per x axis (``"steps"``, ``"seconds"``): ``(axes_x, figure, axes)``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes_x = (x,) if isinstance(x, str) else tuple(x)
    if not axes_x or any(a not in _X_AXES for a in axes_x):
        raise ValueError(f"x={x!r} must be 'steps', 'seconds' or a sequence of them")
    fig, axs = plt.subplots(1, len(axes_x), figsize=(7 * len(axes_x), 4), squeeze=False)
    return axes_x, fig, axs[0]


def _save_panels(
    fig: Any, axs: Any, axes_x: tuple[str, ...], seconds: str, ylabel: str, title: str, path: Any
) -> None:
    import matplotlib.pyplot as plt

    for ax, axis in zip(axs, axes_x):
        ax.set_xlabel("env steps" if axis == "steps" else seconds)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(title)
    fig.tight_layout()
    out = os.fspath(path)
    try:
        with atomic_path(out, suffix=os.path.splitext(out)[1]) as tmp:
            fig.savefig(tmp, dpi=120)
    finally:
        plt.close(fig)


def _as_results(results: Sequence[ComparisonResult | str | os.PathLike]) -> list[ComparisonResult]:
    out = [r if isinstance(r, ComparisonResult) else ComparisonResult.load(r) for r in results]
    if not out:
        raise ValueError("results is empty: pass one ComparisonResult (or compare.json) per seed")
    envs = {r.env_id for r in out}
    if len(envs) > 1:
        raise ValueError(f"results mix envs {sorted(envs)}: summarise one env at a time")
    return out


def _by_algo(results: list[ComparisonResult]) -> dict[str, list[dict[str, Any]]]:
    rows: dict[str, list[dict[str, Any]]] = {}
    for result in results:
        for row in result.rows:
            rows.setdefault(row["algo"], []).append(row)
    return rows


def summarise_seeds(
    results: Sequence[ComparisonResult | str | os.PathLike],
    *,
    at_seconds: float | None = None,
    level: float = 0.95,
) -> dict[str, dict[str, Any]]:
    """Summarise one comparison run once per seed: per agent, the IQM of every final evaluation
    episode, the IQM of the seed means with its bootstrap interval, the worst seed and the
    training seconds; with ``at_seconds`` also the evaluation return each seed had reached by then.

    :param results: one :class:`ComparisonResult` (or the path of its ``compare.json``) per seed,
        all of one env
    :param at_seconds: training seconds at which to read each seed's ``curve`` (runs made with
        ``eval_freq``; without one, the final evaluation at the row's ``train_seconds``): its last
        evaluation at or before that time, e.g. the training time of another agent's slowest seed
        for an equal-wall-time comparison
    :param level: confidence level of the intervals (:func:`ccmbrl.stats.iqm_ci`)
    :return: ``{algo: {"seeds", "seed_means", "iqm_episodes", "iqm_seed_means" (point, low,
        high), "worst_seed", "train_seconds" (per seed), "median_train_seconds", "timesteps"}}``
        and, with ``at_seconds``, ``"at_seconds"``: ``{"seconds", "seed_means", "timesteps",
        "iqm_seed_means"}`` (a seed with no evaluation by then counts as ``nan``)
    """
    from ccmbrl.stats import iqm, iqm_ci

    out: dict[str, dict[str, Any]] = {}
    for algo, rows in _by_algo(_as_results(results)).items():
        means = [float(r["mean_return"]) for r in rows]
        episodes = [x for r in rows for x in r.get("returns", [])]
        seconds = [float(r["train_seconds"]) for r in rows]
        summary: dict[str, Any] = {
            "seeds": len(rows),
            "seed_means": means,
            "iqm_episodes": float(iqm(np.asarray(episodes))) if episodes else math.nan,
            "iqm_seed_means": iqm_ci(means, level=level),
            "worst_seed": float(min(means)),
            "train_seconds": seconds,
            "median_train_seconds": float(np.median(seconds)),
            "timesteps": sorted({int(r["timesteps"]) for r in rows}),
        }
        if at_seconds is not None:
            reached, steps = [], []
            for r in rows:
                curve = r.get("curve") or [r]  # no curve: the final evaluation only
                points = [p for p in curve if p["train_seconds"] <= at_seconds]
                reached.append(points[-1]["mean_return"] if points else math.nan)
                steps.append(points[-1]["timesteps"] if points else 0)
            summary["at_seconds"] = {
                "seconds": float(at_seconds),
                "seed_means": reached,
                "timesteps": steps,
                "iqm_seed_means": iqm_ci(reached, level=level),
            }
        out[algo] = summary
    return out


def plot_eval_curves(
    results: Sequence[ComparisonResult | str | os.PathLike],
    path: str | os.PathLike,
    *,
    x: str | Sequence[str] = ("steps", "seconds"),
    title: str | None = None,
) -> list[str]:
    """Draw the evaluation return of every agent over several seeds against env steps and/or
    training seconds: one thin line per seed, the median over seeds bold. A row without a
    ``curve`` (trained without ``eval_freq``) is one point per seed, its final evaluation.

    :param results: one :class:`ComparisonResult` (or its ``compare.json`` path) per seed
    :param path: image file to write, atomically
    :param x: ``"steps"``, ``"seconds"`` (training seconds, evaluations left out) or both
    :param title: figure title (default: the env id and the number of seeds)
    :return: the agents drawn
    """
    loaded = _as_results(results)
    axes_x, fig, axs = _panels(x)
    key = {"steps": "timesteps", "seconds": "train_seconds"}
    by_algo = _by_algo(loaded)
    for i, (algo, rows) in enumerate(by_algo.items()):
        color = f"C{i}"
        curves = [r.get("curve") or [r] for r in rows]  # no curve: the final evaluation only
        n = min(len(c) for c in curves)
        for ax, axis in zip(axs, axes_x):
            for c in curves:
                ax.plot([p[key[axis]] for p in c], [p["mean_return"] for p in c], color=color,
                        alpha=0.25, lw=0.8, marker="." if len(c) == 1 else None)  # fmt: skip
            xs = np.median([[p[key[axis]] for p in c[:n]] for c in curves], axis=0)
            ys = np.median([[p["mean_return"] for p in c[:n]] for c in curves], axis=0)
            ax.plot(xs, ys, color=color, lw=2.2, marker="o", ms=4,
                    label=f"{algo} (median of {len(rows)} seeds)")  # fmt: skip
    title = title or f"{loaded[0].env_id}: evaluation return, {len(loaded)} runs"
    _save_panels(fig, axs, axes_x, "training wall time (s)", "evaluation return", title, path)
    return list(by_algo)


def plot_runs(
    tensorboard_log: str | os.PathLike,
    path: str | os.PathLike,
    *,
    tag: str = "rollout/ep_rew_mean",
    runs: Sequence[str] | None = None,
    title: str | None = None,
    x: str | Sequence[str] = "steps",
) -> list[str]:
    """Overlay one scalar of several TensorBoard runs (read with tensorboard's EventAccumulator).

    :param tensorboard_log: the log root holding the run folders
    :param path: image file to write (``.png``, ``.svg``, …), atomically
    :param tag: the scalar to draw
    :param runs: run folder names (default: every folder under the root that logged ``tag``)
    :param title: figure title (default: the tag)
    :param x: the horizontal axis, ``"steps"`` (env steps) or ``"seconds"`` (wall time since the
        run's event file was opened, i.e. since ``learn`` set up its logger), or both, e.g.
        ``("steps", "seconds")`` for one panel each
    :return: the run names drawn
    """
    curves = read_curves(tensorboard_log, tag=tag, runs=runs)
    axes_x, fig, axs = _panels(x)
    for name, curve in curves.items():
        for ax, axis in zip(axs, axes_x):
            ax.plot(curve[axis], curve["values"], marker=".", label=name)
    _save_panels(fig, axs, axes_x, "wall time (s)", tag, title or tag, path)
    return list(curves)


def read_curves(
    tensorboard_log: str | os.PathLike,
    *,
    tag: str = "rollout/ep_rew_mean",
    runs: Sequence[str] | None = None,
) -> dict[str, dict[str, np.ndarray]]:
    """One scalar of several TensorBoard runs, against env steps and against wall time.

    :param tensorboard_log: the log root holding the run folders
    :param tag: the scalar to read
    :param runs: run folder names (default: every folder under the root that logged ``tag``)
    :return: ``{run name: {"steps", "seconds", "values"}}``, arrays in logging order; seconds
        count from the run's first event, which SB3's logger writes when ``learn`` opens it
    """
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    root = os.fspath(tensorboard_log)
    if not os.path.isdir(root):
        raise ValueError(
            f"tensorboard_log={root!r} is not a folder: pass the root compare wrote to"
        )
    names = (
        sorted(runs)
        if runs is not None
        else sorted(d for d in os.listdir(root) if os.path.isdir(os.path.join(root, d)))
    )
    curves = {}
    for name in names:
        acc = EventAccumulator(os.path.join(root, name), size_guidance={"scalars": 0})
        acc.Reload()
        if tag not in acc.Tags().get("scalars", []):
            continue
        events = acc.Scalars(tag)
        start = acc.FirstEventTimestamp()
        curves[name] = {
            "steps": np.array([e.step for e in events], dtype=np.int64),
            "seconds": np.array([e.wall_time - start for e in events], dtype=np.float64),
            "values": np.array([e.value for e in events], dtype=np.float64),
        }
    if not curves:
        raise ValueError(
            f"no run under {root!r} logged {tag!r}: train agents with tensorboard_log={root!r}"
        )
    return curves
