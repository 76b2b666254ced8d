"""The argument parser of ``ccmbrl``: subcommands, their flags and help."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from ccmbrl.cli.commands import (
    DEMO_ENV,
    cmd_collect,
    cmd_compare,
    cmd_demo,
    cmd_evaluate,
    cmd_run,
    cmd_sweep,
    cmd_train,
)


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows ``(default: …)`` for every option with a real default and help that names none."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if "default" in text or action.required or default is None or default is False:
            return text
        if default is argparse.SUPPRESS:
            return text
        return super()._get_help_string(action)


class _Names(Sequence[str]):
    """The names of a registry (world models, planners), read on first use.

    argparse only reads ``choices`` to check a given value or to print help, so ``ccmbrl
    --help``, ``--version`` and the subcommands that do not take the option stay fast.
    """

    def __init__(self, load) -> None:
        self._load = load
        self._names: list[str] | None = None

    def _get(self) -> list[str]:
        if self._names is None:
            self._names = sorted(self._load())
        return self._names

    def __getitem__(self, i):  # type: ignore[override]
        return self._get()[i]

    def __len__(self) -> int:
        return len(self._get())

    def __contains__(self, name: object) -> bool:
        return name in self._get()

    def canonical(self, text: str) -> str:
        """``text`` as the registry spells it (case-insensitive); unknown names pass unchanged,
        for argparse to report with the valid choices.

        :param text: the value given on the command line
        :return: the registered name, or ``text``
        """
        by_lower = {n.lower(): n for n in self._get()}
        return by_lower.get(text.lower(), text)


def _model_names() -> list[str]:
    from ccmbrl.models import MODELS

    return list(MODELS)


def _planner_names() -> list[str]:
    from ccmbrl.planning import PLANNERS

    return list(PLANNERS)


MODEL_NAMES = _Names(_model_names)


PLANNER_NAMES = _Names(_planner_names)


def _sweep_presets() -> list[str]:
    from ccmbrl.sweep import NAMED_PRESETS

    return list(NAMED_PRESETS)


def _sweep_protocols() -> list[str]:
    from ccmbrl.sweep import PROTOCOLS

    return list(PROTOCOLS)


SWEEP_PRESETS = _Names(_sweep_presets)
SWEEP_PROTOCOLS = _Names(_sweep_protocols)


#: Start-state samplers of ``collect`` (:func:`ccmbrl.data.collect`).
SAMPLERS = ("uniform", "rollout")


#: What each subcommand's torch threads are for (see :mod:`ccmbrl.threads`).
_THREAD_WORK = {
    "run": "fit",
    "train": "fit",
    "evaluate": "plan",
    "collect": "plan",
    "compare": "plan",
}


def _threads_arg(text: str) -> int | str:
    from ccmbrl.threads import resolve_threads

    try:
        resolve_threads(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return "auto" if text.strip().lower() == "auto" else int(text)


def _with_threads(fn, work: str | None):
    """``fn`` run after setting torch's threads by ``--threads`` (``None``: ``fn`` sets them)."""

    def run(args: argparse.Namespace) -> int:
        if work is not None:
            from ccmbrl.threads import set_threads

            set_threads(args.threads, work=work)
        return fn(args)

    run.__doc__, run.__name__ = fn.__doc__, fn.__name__
    return run


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``ccmbrl`` command.

    :return: the parser
    """
    from ccmbrl import __version__

    p = argparse.ArgumentParser(
        prog="ccmbrl",
        description="Controllability-constrained model-based RL: the paper's experiments.",
        formatter_class=_HelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    def add(name: str, fn, help_: str) -> argparse.ArgumentParser:
        sp = sub.add_parser(name, help=help_, description=help_, formatter_class=_HelpFormatter)
        sp.set_defaults(func=_with_threads(fn, _THREAD_WORK.get(name)))
        sp.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
        sp.add_argument(
            "--threads",
            type=_threads_arg,
            default="auto",
            metavar="N|auto",
            help="torch threads: auto = 1 for planning and evaluation, the idle cores for "
            "training (shared among sweep workers); see ccmbrl.threads",
        )
        return sp

    def env_args(
        sp: argparse.ArgumentParser,
        required: bool = True,
        default: str = "the sweep preset, e.g. dt=0.1",
    ) -> None:
        sp.add_argument("--env", required=required, default=DEMO_ENV, help="pixel env id")
        sp.add_argument(
            "--env-kwarg",
            action="append",
            metavar="KEY=VALUE",
            help=f"gym.make argument, repeatable (default: {default})",
        )

    sp = add(
        "demo",
        cmd_demo,
        "the main job: swing the pendulum up from pixels, next to the oracle (~10 min on 2 cores)",
    )
    sp.add_argument(
        "--env",
        default=DEMO_ENV,
        help="pixel env: any ccmbrl/Pixel* id (its own protocol and horizon; the pendulum keeps "
        "the embedded dt = 0.1, 10 starts × 50 steps)",
    )
    sp.add_argument("--out", default="demo_out", help="output folder")
    sp.add_argument(
        "--seed", type=int, default=None, help="seed of data, models and planner (default 0)"
    )
    sp.add_argument(
        "--beta", type=float, default=None, help="β of the regularised row (default 1e-4)"
    )
    sp.add_argument("--quick", action="store_true", help="a seconds-long smoke run")

    sp = add("run", cmd_run, "run one experiment spec (JSON, ccmbrl.experiment.ExperimentSpec)")
    sp.add_argument("spec", metavar="SPEC.json", help="the spec file")
    sp.add_argument("--out", help="result JSON to write (default: SPEC.result.json beside it)")

    sp = add("collect", cmd_collect, "collect a transition dataset from a pixel env")
    env_args(sp)
    sp.add_argument("--n", type=int, default=15_000, help="number of transitions")
    sp.add_argument(
        "--sampler",
        default="uniform",
        choices=SAMPLERS,
        help="start states: uniform over the state box, or rollout (random actions)",
    )
    sp.add_argument("--seed", type=int, default=0, help="seed of the states and actions")
    sp.add_argument("--out", required=True, help="dataset folder to write")

    sp = add("train", cmd_train, "train a world model, optionally with ControllabilityLoss")
    env_args(sp)
    sp.add_argument("--data", help="dataset folder (default: collect --n fresh transitions)")
    sp.add_argument("--n", type=int, default=15_000, help="transitions to collect without --data")
    sp.add_argument(
        "--model",
        type=MODEL_NAMES.canonical,
        choices=MODEL_NAMES,
        metavar="MODEL",
        help="registered world model, any case: %(choices)s (default: the one MPCAgent builds "
        "for the env: FrameAE for pixels, MLP for states)",
    )
    sp.add_argument("--beta", type=float, default=0.0, help="controllability weight β ≥ 0")
    sp.add_argument(
        "--criterion",
        default="log_det",
        choices=["log_det", "log_min_eig"],
        help="what the regulariser raises: ln det W (all directions) or ln λmin W (the weakest)",
    )
    sp.add_argument("--epochs", type=int, help="passes over the dataset (default: the recipe's)")
    sp.add_argument("--batch-size", type=int, help="minibatch size (default: the recipe's)")
    sp.add_argument("--lr", type=float, help="Adam learning rate (default: the recipe's)")
    sp.add_argument("--seed", type=int, default=0, help="seed of data, initialisation, batches")
    sp.add_argument("--init-from", help="saved model to fine-tune from")
    sp.add_argument(
        "--resume",
        nargs="?",
        const=True,
        metavar="CKPT",
        help="continue an interrupted run from its checkpoint (default CKPT: --out)",
    )
    sp.add_argument("--tensorboard-log", default="runs", help="TensorBoard folder")
    sp.add_argument("--out", required=True, help="model file to write (.pt)")

    sp = add("evaluate", cmd_evaluate, "closed-loop MPC evaluation of a saved model")
    env_args(sp)
    sp.add_argument("--model", required=True, help="saved model (.pt), or 'oracle'")
    sp.add_argument("--protocol", help="evaluation protocol (default: the env's sweep preset)")
    sp.add_argument(
        "--planner",
        type=str.lower,
        choices=PLANNER_NAMES,
        metavar="PLANNER",
        help="planner: %(choices)s (default: the sweep preset's, with its settings)",
    )
    sp.add_argument("--horizon", type=int, help="planning horizon (default: the protocol's)")
    sp.add_argument("--starts", type=int, help="start states (default: the sweep preset's)")
    sp.add_argument("--steps", type=int, help="steps per episode (default: the protocol's)")
    sp.add_argument(
        "--state-r", type=float, help="action weight of the true cost (default: the preset's)"
    )
    sp.add_argument("--data", help="dataset for ln det W / ln λmin W")
    sp.add_argument("--seed", type=int, default=0, help="seed of the start states and planner")

    sp = add("sweep", cmd_sweep, "β sweep: train and evaluate one model per (β, seed); resumable")
    sp.add_argument("--env", default=None, help="pixel env id (default: the preset's, else "
                    f"{DEMO_ENV})")  # fmt: skip
    sp.add_argument(
        "--env-kwarg",
        action="append",
        metavar="KEY=VALUE",
        help="gym.make argument, repeatable (default: the sweep preset, e.g. dt=0.1)",
    )
    sp.add_argument(
        "--preset",
        default=None,
        choices=SWEEP_PRESETS,
        help="a named sweep preset instead of the env's default one (frameae: FrameAE on the "
        "pixel pendulum, the regulariser in its latent-dynamics refit, planned on the return)",
    )
    sp.add_argument(
        "--betas",
        default=None,
        help="comma-separated β list (default: the paper's nine, 0 … 5; with --quick: 0,0.5)",
    )
    sp.add_argument(
        "--seeds", type=int, default=None, help="number of seeds (default: 3; with --quick: 2)"
    )
    sp.add_argument(
        "--protocol",
        default=None,
        choices=SWEEP_PROTOCOLS,
        help="finetune every β from one β = 0 base model per seed (the paper's), train each "
        "from scratch, or refit only the latent dynamics of one base per seed (decoupled models "
        "such as FrameAE); default: the preset's, else finetune",
    )
    sp.add_argument("--out", required=True, help="output folder (rerun to resume)")
    sp.add_argument("--quick", action="store_true", help="tiny budget, for trying it out")
    sp.add_argument(
        "--backend",
        default="local",
        choices=["local", "ray"],
        help="local process pool, or Ray Tune (pip install 'ccmbrl[ray]')",
    )
    sp.add_argument("--workers", type=int, default=None, help="parallel workers (default: CPUs)")
    sp.add_argument(
        "--fresh", action="store_true", help="recompute cached results of other settings"
    )
    sp.add_argument("--n-train", type=int, help="training transitions per seed")
    sp.add_argument("--epochs-base", type=int, help="epochs of the β = 0 base model")
    sp.add_argument("--epochs-finetune", type=int, help="epochs of each fine-tuned model")
    sp.add_argument("--batch-size", type=int, help="minibatch size (default: the preset's)")
    sp.add_argument("--lr", type=float, help="Adam learning rate (default: the preset's)")
    sp.add_argument("--starts", type=int, help="MPC start states per model")
    sp.add_argument("--steps", type=int, help="MPC steps per episode")
    sp.add_argument("--no-oracle", action="store_true", help="skip the StateOracle reference")
    sp.add_argument(
        "--model-kwarg",
        action="append",
        metavar="KEY=VALUE",
        help="world-model argument, repeatable (e.g. architecture=generic)",
    )
    sp.add_argument(
        "--loss-kwarg",
        action="append",
        metavar="KEY=VALUE",
        help="ControllabilityLoss argument, repeatable (e.g. criterion=log_min_eig; target=-20 "
        "makes every β > 0 the start of the automatic β, dual ascent to that ln det W)",
    )

    sp = add("compare", cmd_compare, "MPC agent vs Stable-Baselines3 agents on one env")
    env_args(sp, required=False, default="the env's own")
    sp.add_argument("--algos", help="comma-separated, e.g. MPC,PPO,SAC (default: per env)")
    sp.add_argument("--timesteps", type=int, default=20_000, help="env steps per agent")
    sp.add_argument(
        "--algo-timesteps",
        action="append",
        metavar="ALGO=STEPS",
        help="one agent's budget instead of --timesteps, repeatable (e.g. MPC=5000)",
    )
    sp.add_argument(
        "--mpc-kwarg",
        action="append",
        metavar="KEY=VALUE",
        help="MPCAgent argument, repeatable, values parsed as JSON (e.g. refit_growth=1.5)",
    )
    sp.add_argument("--episodes", type=int, default=5, help="evaluation episodes per agent")
    sp.add_argument(
        "--eval-freq",
        type=int,
        metavar="STEPS",
        help="also evaluate every STEPS env steps during training (eval curves in compare.json "
        "and eval_curves.png; train seconds then leave these evaluations out)",
    )
    sp.add_argument("--seed", type=int, default=0, help="seed of every agent and evaluation")
    sp.add_argument("--out", default="compare_out", help="output folder")
    return p
