"""Where the online pixel agent's wall time goes: ``MPCAgent(env="ccmbrl/PixelPendulum-v1")``
with its default arguments, ``learn(N)``, one torch thread.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_online.py [--steps 1000] [--seed 0]
[--recipe-refits] [--refit-growth G] [--quick]``; writes ``benchmarks/results/online.json``.

Nothing in the library is edited: the benchmark wraps, on the agent it builds, the VecEnv's
``step`` (physics and rendering), ``predict`` (encoding and planning, once per MPC step), the
random-phase sampler, the replay-buffer writes, ``train`` (one refit), and inside a refit
(:func:`ccmbrl.recipes.train_model`) the autoencoder's ``fit``, the latent-dynamics refit
``ccmbrl.recipes.fit_dynamics`` split into encoding the buffer and the inner ``fit``, and the
calls of the β = 0 controllability diagnostic (``ControllabilityLoss``) inside it. ``learn``
minus the timed parts is the rest (callbacks, logging, the loop itself).

Figures: per-call medians (ms), totals (s) and shares of the ``learn`` wall time, and every
refit's split as the buffer grows. The training returns (``ep_info_buffer``) are printed too:
they are seed-deterministic, so a change meant not to alter learning must leave them unchanged.

``--recipe-refits`` runs a second configuration in the same run, from the same seed: refits with
the recipe's ``refit_epochs`` (FrameAE's ``train_defaults``) where the agent passes its
``n_epochs``, and prints the ratio of the medians. ``--refit-growth G`` runs another, the agent
with ``refit_growth=G`` (the autoencoder refitted only once the buffer has grown by ``G``), and
prints the ratio of the ``learn`` wall times. Both change what the agent learns, so their
training returns are printed next to the defaults'.
"""

from __future__ import annotations

import argparse
import functools
import platform
import statistics
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import torch
from _common import write_result

import ccmbrl  # noqa: F401  (registers the ccmbrl/ ids)
from ccmbrl import recipes, training
from ccmbrl.agents import MPCAgent
from ccmbrl.agents import mpc as mpc_module

ENV_ID = "ccmbrl/PixelPendulum-v1"


class Timers:
    """Wall-clock durations per named part; ``phase`` is the innermost timed part running."""

    def __init__(self) -> None:
        self.calls: dict[str, list[float]] = defaultdict(list)
        self.refits: list[dict[str, float]] = []
        self.stack: list[str] = ["learn"]

    def wrap(self, name: str, fn: Callable[..., Any], nested: bool = False) -> Callable[..., Any]:
        """``fn`` with each call's duration appended to ``calls[name]``.

        :param name: the part's name
        :param fn: the callable to time
        :param nested: a part inside others: recorded as ``name@<enclosing part>``
        :return: the timed callable
        """

        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            key = f"{name}@{self.stack[-1]}" if nested else name
            self.stack.append(name)
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.calls[key].append(time.perf_counter() - t0)
                self.stack.pop()

        return timed


class TimedPlugin:
    """A loss plugin whose calls are timed; every other attribute is the plugin's own.

    :param plugin: the plugin to time (e.g. the agent's ``ControllabilityLoss``)
    :param timers: where the durations go (``calls["controllability"]``)
    """

    def __init__(self, plugin: Any, timers: Timers) -> None:
        self._plugin, self._timers = plugin, timers

    def __call__(self, model: Any, batch: Any, z: torch.Tensor) -> Any:
        t0 = time.perf_counter()
        try:
            return self._plugin(model, batch, z)
        finally:
            self._timers.calls["controllability"].append(time.perf_counter() - t0)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._plugin, name)


def instrument(agent: MPCAgent, timers: Timers) -> Callable[[], None]:
    """Wrap the agent's parts (see the module docstring) with timers.

    :param agent: a freshly built agent
    :param timers: where the durations go
    :return: a function undoing the module-level patches
    """
    env = agent.env
    assert env is not None
    env.step = timers.wrap("env_step", env.step)  # type: ignore[method-assign]
    agent.predict = timers.wrap("predict", agent.predict)  # type: ignore[method-assign]
    model = agent.world_model
    inner_fit_model = getattr(model, "dynamics", None)
    # the recipe's latent-dynamics stage runs through its runner table: time it there
    original_dynamics = recipes.STAGE_RUNNERS["fit_dynamics"]
    recipes.STAGE_RUNNERS["fit_dynamics"] = timers.wrap(
        "dynamics_refit", original_dynamics, nested=True
    )
    agent.plugins = [TimedPlugin(p, timers) for p in agent.plugins]
    # the planning proper: the policy's MPCController.plan (latents -> actions), or, in a policy
    # without a controller, the planner's plan
    planning = getattr(agent.policy, "controller", None) or agent.policy.planner
    planning.plan = timers.wrap("planner_plan", planning.plan, nested=True)
    if hasattr(model, "_pixels"):  # FrameAE's frame preprocessing (pool, blur): no gradient
        model._pixels = timers.wrap("pixels", model._pixels, nested=True)
    model.prepare = timers.wrap("prepare", model.prepare, nested=True)

    original_fit = training.fit
    originals = {name: getattr(training, name) for name in ("dataset_tensors", "data_fingerprint")}
    original_grid = training._image_grid

    @functools.wraps(original_fit)
    def timed_fit(fit_model: Any, *args: Any, **kwargs: Any) -> Any:
        name = "dynamics_fit" if fit_model is inner_fit_model else "autoencoder_fit"
        return timers.wrap(name, original_fit, nested=True)(fit_model, *args, **kwargs)

    original_train = agent.train

    def timed_train() -> None:
        before = {k: len(v) for k, v in timers.calls.items()}
        n = len(agent.replay_buffer)
        t0 = time.perf_counter()
        original_train()
        total = time.perf_counter() - t0

        def new(name: str) -> float:
            return sum(timers.calls[name][before.get(name, 0) :])

        refit = new("dynamics_refit@refit")
        ae = new("autoencoder_fit@refit")
        ae_checks = sum(
            new(f"{part}@autoencoder_fit")
            for part in ("dataset_tensors", "data_fingerprint", "prepare", "image_grid")
        )
        timers.refits.append(
            {
                "buffer": n,
                "total_s": total,
                "autoencoder_fit_s": ae,
                "autoencoder_setup_s": ae_checks,
                "autoencoder_pixels_s": new("pixels@autoencoder_fit"),
                "dynamics_encode_s": refit - new("dynamics_fit@dynamics_refit"),
                "dynamics_fit_s": new("dynamics_fit@dynamics_refit"),
                "controllability_s": new("controllability"),
            }
        )

    agent.train = timers.wrap("refit", timed_train)  # type: ignore[method-assign]
    agent._store_step = timers.wrap("buffer_store", agent._store_step)  # type: ignore[method-assign]
    training.fit = timed_fit
    for name, fn in originals.items():
        setattr(training, name, timers.wrap(name, fn, nested=True))
    training._image_grid = timers.wrap("image_grid", original_grid, nested=True)

    def undo() -> None:
        recipes.STAGE_RUNNERS["fit_dynamics"] = original_dynamics
        training.fit = original_fit
        training._image_grid = original_grid
        for name, fn in originals.items():
            setattr(training, name, fn)

    return undo


def median_ms(values: list[float]) -> float:
    """Median of durations in seconds, in milliseconds (NaN for none)."""
    return 1e3 * statistics.median(values) if values else float("nan")


def recipe_refit_epochs(train_model: Callable[..., Any]) -> Callable[..., Any]:
    """``train_model`` with the caller's ``epochs`` dropped on refits, so the recipe's
    ``refit_epochs`` apply (FrameAE: 3). The agent passes its ``n_epochs`` (the recipe's first-fit
    15, filled in at construction) to every refit, so today they never do.

    :param train_model: :func:`ccmbrl.recipes.train_model`
    :return: the wrapped function
    """

    @functools.wraps(train_model)
    def wrapped(model: Any, dataset: Any, *, refit: bool = False, **kwargs: Any) -> Any:
        if refit:
            kwargs["epochs"] = None
        return train_model(model, dataset, refit=refit, **kwargs)

    return wrapped


def profile(
    steps: int, seed: int, recipe_refits: bool = False, refit_growth: float = 1.0
) -> dict[str, Any]:
    """Build the default pixel agent, ``learn(steps)`` with the timers on, and summarise.

    :param steps: ``total_timesteps``
    :param seed: the agent's seed
    :param recipe_refits: refit with the recipe's ``refit_epochs`` (:func:`recipe_refit_epochs`)
        instead of the agent's ``n_epochs``: this changes what the agent learns
    :param refit_growth: the agent's ``refit_growth`` (1.0: its default)
    :return: the figures (JSON-serialisable)
    """
    timers = Timers()
    t0 = time.perf_counter()
    agent = MPCAgent(env=ENV_ID, seed=seed, refit_growth=refit_growth)
    setup_s = time.perf_counter() - t0
    undo = instrument(agent, timers)
    original_train_model = mpc_module.train_model
    if recipe_refits:
        mpc_module.train_model = recipe_refit_epochs(original_train_model)
    try:
        t0 = time.perf_counter()
        agent.learn(steps)
        learn_s = time.perf_counter() - t0
    finally:
        undo()
        mpc_module.train_model = original_train_model
    calls = timers.calls
    total = {k: sum(v) for k, v in calls.items()}
    refits = timers.refits
    plan = total.get("planner_plan@predict", 0.0)
    ae = sum(r["autoencoder_fit_s"] for r in refits)
    ae_setup = sum(r["autoencoder_setup_s"] for r in refits)
    ae_pixels = sum(r["autoencoder_pixels_s"] for r in refits)
    parts = {
        "env step + render": total.get("env_step", 0.0),
        "predict: planner.plan": plan,
        "predict: encode + SB3 predict overhead": total.get("predict", 0.0) - plan,
        "replay buffer writes": total.get("buffer_store", 0.0),
        "refit: AE fit, gradient steps": ae - ae_setup - ae_pixels,
        "refit: AE fit, frame pooling + blur (_pixels)": ae_pixels,
        "refit: AE fit, checks, prepare, image log": ae_setup,
        "refit: dynamics, encode buffer": sum(r["dynamics_encode_s"] for r in refits),
        "refit: dynamics fit (no diagnostic)": sum(
            r["dynamics_fit_s"] - r["controllability_s"] for r in refits
        ),
        "refit: controllability diagnostic": sum(r["controllability_s"] for r in refits),
        "refit: rest (buffer view, logs)": sum(
            r["total_s"] - r["autoencoder_fit_s"] - r["dynamics_encode_s"] - r["dynamics_fit_s"]
            for r in refits
        ),
    }
    parts["rest of learn (loop, random actions, callbacks)"] = learn_s - sum(parts.values())
    return {
        "steps": steps,
        "seed": seed,
        "config": (
            "recipe refit_epochs"
            if recipe_refits
            else f"refit_growth={refit_growth:g}"
            if refit_growth != 1.0
            else "agent defaults"
        ),
        "setup_s": setup_s,
        "learn_s": learn_s,
        "parts_s": parts,
        "shares": {k: v / learn_s for k, v in parts.items()},
        "median_ms": {
            "env_step": median_ms(calls.get("env_step", [])),
            "predict": median_ms(calls.get("predict", [])),
            "planner_plan": median_ms(calls.get("planner_plan@predict", [])),
            "refit": median_ms(calls.get("refit", [])),
            "autoencoder_fit": median_ms([r["autoencoder_fit_s"] for r in refits]),
            "dynamics_encode": median_ms([r["dynamics_encode_s"] for r in refits]),
            "dynamics_fit": median_ms([r["dynamics_fit_s"] for r in refits]),
            "controllability_call": median_ms(calls.get("controllability", [])),
            "image_grid": median_ms(calls.get("image_grid@autoencoder_fit", [])),
        },
        "counts": {k: len(v) for k, v in calls.items()},
        "refits": refits,
        "training_returns": [round(float(e["r"]), 2) for e in agent.ep_info_buffer],
        "agent": {
            "n_epochs": agent.n_epochs,
            "batch_size": agent.batch_size,
            "learning_starts": agent.learning_starts,
            "train_freq": agent.train_freq,
            "horizon": agent.horizon,
            "planner": agent.planner,
        },
    }


def report(result: dict[str, Any]) -> None:
    """Print one profile's figures.

    :param result: what :func:`profile` returned
    """
    print(
        f"[{result['config']}] learn({result['steps']}) seed {result['seed']}: "
        f"{result['learn_s']:.1f} s "
        f"(setup {result['setup_s']:.1f} s); agent {result['agent']}"
    )
    print(f"{'part':<50} {'total s':>9} {'share':>7}")
    for name, seconds in result["parts_s"].items():
        print(f"{name:<50} {seconds:>9.1f} {100 * result['shares'][name]:>6.1f}%")
    print("medians per call (ms; the fits and the encoding: per refit):")
    for name, ms in result["median_ms"].items():
        print(f"  {name:<22} {ms:>10.2f}")
    columns = ("refit s", "AE fit", "AE pix", "AE setup", "encode", "dyn fit", "ctrl")
    print(f"{'buffer':>7}", *(f"{c:>8}" for c in columns))
    for r in result["refits"]:
        figures = (
            r["total_s"],
            r["autoencoder_fit_s"],
            r["autoencoder_pixels_s"],
            r["autoencoder_setup_s"],
            r["dynamics_encode_s"],
            r["dynamics_fit_s"],
            r["controllability_s"],
        )
        print(f"{r['buffer']:>7}", *(f"{x:>8.2f}" for x in figures))
    print("training returns:", result["training_returns"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000, help="learn(total_timesteps)")
    parser.add_argument("--seed", type=int, default=0, help="the agent's seed")
    parser.add_argument(
        "--quick",
        action="store_true",
        help="learn(500): the random phase, one fit and 100 MPC steps (make bench --quick)",
    )
    parser.add_argument(
        "--recipe-refits",
        action="store_true",
        help="also run, after the defaults, refits with the recipe's refit_epochs (FrameAE: 3 "
        "autoencoder epochs instead of 15; changes what the agent learns) and compare",
    )
    parser.add_argument(
        "--refit-growth",
        type=float,
        default=None,
        help="also run the agent with this refit_growth (e.g. 1.5: the autoencoder refitted "
        "once the buffer has grown by 1.5x; changes what the agent learns) and compare",
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    steps = 500 if args.quick else args.steps
    result: dict[str, Any] = {"defaults": profile(steps, args.seed)}
    report(result["defaults"])
    if args.recipe_refits:
        result["recipe_refits"] = other = profile(steps, args.seed, recipe_refits=True)
        print()
        report(other)
        base = result["defaults"]
        ratio = {
            "learn": base["learn_s"] / other["learn_s"],
            "refit_median": base["median_ms"]["refit"] / other["median_ms"]["refit"],
            "autoencoder_fit_median": base["median_ms"]["autoencoder_fit"]
            / other["median_ms"]["autoencoder_fit"],
        }
        result["speedup"] = ratio
        print(
            f"\ndefaults / recipe refits: learn {ratio['learn']:.2f}x, refit median "
            f"{ratio['refit_median']:.2f}x, autoencoder fit median "
            f"{ratio['autoencoder_fit_median']:.2f}x (the same seed; training returns above, "
            "the defaults' first)"
        )
    if args.refit_growth is not None:
        result["refit_growth"] = grown = profile(steps, args.seed, refit_growth=args.refit_growth)
        print()
        report(grown)
        base = result["defaults"]
        result["refit_growth_speedup"] = {
            "learn": base["learn_s"] / grown["learn_s"],
            "autoencoder_fit_total": sum(r["autoencoder_fit_s"] for r in base["refits"])
            / max(sum(r["autoencoder_fit_s"] for r in grown["refits"]), 1e-9),
        }
        print(
            f"\ndefaults / refit_growth={args.refit_growth:g}: learn "
            f"{result['refit_growth_speedup']['learn']:.2f}x, autoencoder fits in total "
            f"{result['refit_growth_speedup']['autoencoder_fit_total']:.2f}x (the same seed)"
        )
    base = result["defaults"]
    result["summary"] = [  # the rows benchmarks/run_all.py shows
        {"name": f"learn({steps}) wall time", "value": float(base["learn_s"]), "unit": "s"},
        {"name": "planning per MPC step (median)", "value": base["median_ms"]["planner_plan"],
         "unit": "ms"},
        {"name": "refit (median)", "value": base["median_ms"]["refit"] / 1e3, "unit": "s"},
        *(
            {"name": f"share: {part}", "value": float(100 * share), "unit": "%"}
            for part, share in base["shares"].items()
            if part in ("predict: planner.plan", "refit: AE fit, gradient steps")
        ),
    ]  # fmt: skip
    result["torch"] = torch.__version__
    result["machine"] = platform.platform()
    print("wrote", write_result("online", result))


if __name__ == "__main__":
    main()
