"""The ``ccmbrl`` command line: ``demo | collect | train | evaluate | sweep | compare``.

Each subcommand is a thin layer over a library function (:func:`ccmbrl.sweep.run_sweep`,
:func:`ccmbrl.data.collect`, :func:`ccmbrl.training.fit`, :mod:`ccmbrl.evaluation`,
:func:`ccmbrl.compare.compare`). Input a user can fix (an unknown env id, a bad β list, an
unwritable output folder) ends with a one-line message and exit code 2, never a traceback.
Env ids with a sweep preset (:data:`ccmbrl.sweep.PRESETS`) get that preset's env settings by
default (the pendulum: the paper's ``dt=0.1``), so ``collect``, ``train``, ``evaluate`` and
``sweep`` agree.
"""

from __future__ import annotations

import argparse
import difflib
import json
import math
import os
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

DEMO_ENV = "ccmbrl/PixelPendulum-v1"


class CLIError(Exception):
    """An error in the user's input: printed as one line, exit code 2."""


# -- argument checks ---------------------------------------------------------------------------
def check_env_id(env_id: str) -> str:
    """The env id if Gymnasium knows it, else a :class:`CLIError` naming close matches.

    :param env_id: e.g. ``"ccmbrl/PixelPendulum-v1"``
    :return: the id
    """
    import gymnasium as gym

    import ccmbrl  # noqa: F401  (registers the ccmbrl/ ids)

    if env_id in gym.registry:
        return env_id
    close = difflib.get_close_matches(env_id, list(gym.registry), n=3, cutoff=0.5)
    pixel = sorted(k for k in gym.registry if k.startswith("ccmbrl/"))
    hint = f" (closest registered ids: {', '.join(close)})" if close else ""
    raise CLIError(f"unknown env id {env_id!r}: use a pixel env, one of {', '.join(pixel)}{hint}")


def check_out_dir(path: str | os.PathLike) -> Path:
    """Create ``path`` if needed and check that files can be written in it.

    :param path: output folder
    :return: the folder
    """
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".ccmbrl-write-test-")
        os.close(fd)
        os.remove(probe)
    except OSError as err:
        raise CLIError(
            f"cannot write to --out {str(path)!r} ({err.strerror or err}): pick a writable folder"
        ) from None
    return path


def check_out_file(path: str | os.PathLike) -> Path:
    """Check that the folder of an output file is writable (created if needed).

    :param path: output file
    :return: the path
    """
    path = Path(path)
    check_out_dir(path.parent if str(path.parent) else Path("."))
    return path


def check_positive(args: argparse.Namespace, *names: str) -> None:
    """Refuse ``--flag 0`` (or negative) for count flags whose ``None`` means "the default".

    :param args: parsed arguments
    :param names: attribute names, e.g. ``"horizon"`` for ``--horizon``
    """
    for name in names:
        value = getattr(args, name, None)
        if value is not None and value < 1:
            flag = "--" + name.replace("_", "-")
            raise CLIError(f"{flag} {value} must be at least 1 (leave {flag} out for the default)")


def load_model_arg(path: str, flag: str) -> Any:
    """A saved world model for ``--model`` / ``--init-from``, or a one-line :class:`CLIError`.

    :param path: the file given
    :param flag: the flag, for the message
    :return: the model (eval mode)
    """
    from ccmbrl.models import WorldModel

    if not Path(path).exists():
        raise CLIError(f"{flag} {path!r} does not exist: train one with `ccmbrl train`")
    try:
        return WorldModel.load(path).eval()
    except (ValueError, TypeError, FileNotFoundError) as err:
        raise CLIError(f"{flag} {path!r}: {err}") from None


def parse_env_kwargs(items: Sequence[str] | None, env_id: str) -> dict[str, Any]:
    """``["dt=0.1", ...]`` → ``{"dt": 0.1}`` (values parsed as JSON, else kept as strings).

    Without items, the env's sweep preset settings (empty when it has none).

    :param items: ``KEY=VALUE`` strings
    :param env_id: env id, for the preset default
    :return: keyword arguments for ``gym.make``
    """
    from ccmbrl.sweep import PRESETS

    if items is None:
        preset = PRESETS.get(env_id)
        return dict(preset.env_kwargs) if preset else {}
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.isidentifier():
            raise CLIError(f"{item!r} is not KEY=VALUE: write e.g. --env-kwarg dt=0.1")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def _betas(text: str) -> list[float]:
    from ccmbrl.sweep import parse_betas

    try:
        return parse_betas(text)
    except ValueError as err:
        raise CLIError(f"--betas {text!r}: {err}") from None


def _make_env(env_id: str, items: Sequence[str] | None):
    """The env for ``--env`` and its ``--env-kwarg`` items (see :func:`parse_env_kwargs`)."""
    import gymnasium as gym

    env_kwargs = parse_env_kwargs(items, env_id)
    try:
        return gym.make(env_id, **env_kwargs)
    except TypeError as err:
        raise CLIError(f"{env_id} does not take {sorted(env_kwargs)}: {err}") from None


# -- subcommands -------------------------------------------------------------------------------
def _sweep(args: argparse.Namespace, env_id: str, betas: list[float], out: Path, **kwargs) -> int:
    """Run :func:`ccmbrl.sweep.run_sweep` with the shared flags, then print its summary."""
    from ccmbrl.report import summary_table
    from ccmbrl.sweep import run_sweep

    result = run_sweep(
        env_id,
        betas,
        out=out,
        workers=args.workers,
        fresh=args.fresh,
        threads=args.threads,
        progress_bar=not args.quiet,
        verbose=1,
        **kwargs,
    )
    print(summary_table(result["summary"]))
    oracle = result.get("oracle")
    if oracle:
        print(
            f"\nStateOracle (same planner): time in goal {oracle['time_in_goal']:.3g}, "
            f"MPC cost {oracle['mpc_cost']:.4g}"
        )
    print(f"\nwritten under {out}/:")
    for name, path in sorted(result["paths"].items()):
        print(f"  {name:8s} {path}")
    print(f"  runs     {out / 'runs'}   (tensorboard --logdir {out / 'runs'})")
    print(
        f"\n{result['reused']} of {result['cells']} cells reused; "
        f"wall time {result['wall_s']:.0f} s"
    )
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """``ccmbrl demo``: β = 0 vs β = 0.5 on the pendulum at a small budget."""
    from ccmbrl.sweep import DEMO, make_config

    out = check_out_dir(args.out)
    cfg = make_config(DEMO_ENV, **DEMO)
    if not args.quiet:
        print(
            f"ccmbrl demo: {DEMO_ENV} (dt = 0.1), β = 0 vs β = 0.5, fine-tuned from one base model "
            f"({cfg.n_train} transitions, {cfg.epochs_base}+{cfg.epochs_finetune} epochs), "
            f"MPC from {cfg.n_starts} hanging starts; results in {out}/"
        )
    return _sweep(args, DEMO_ENV, [0.0, 0.5], out, seeds=1, protocol="finetune", config=cfg)


def cmd_collect(args: argparse.Namespace) -> int:
    """``ccmbrl collect``: a TransitionDataset on disk."""
    from ccmbrl.data import collect

    env_id = check_env_id(args.env)
    out = check_out_file(args.out)
    env = _make_env(env_id, args.env_kwarg)
    ds = collect(env, args.n, sampler=args.sampler, seed=args.seed, progress_bar=not args.quiet)
    env.close()
    path = ds.save(out)
    print(f"{len(ds)} transitions of {env_id} written to {path or out}")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    """``ccmbrl train``: fit a world model (optionally with the controllability regulariser)."""
    import torch

    from ccmbrl.data import TransitionDataset, collect
    from ccmbrl.losses import ControllabilityLoss
    from ccmbrl.models import model_class
    from ccmbrl.training import fit

    env_id = check_env_id(args.env)
    out = check_out_file(args.out)
    if args.beta < 0 or not math.isfinite(args.beta):
        raise CLIError(f"--beta {args.beta} must be a finite number ≥ 0")
    check_positive(args, "epochs", "batch_size", "n")
    if not (args.lr > 0 and math.isfinite(args.lr)):
        raise CLIError(f"--lr {args.lr} must be a finite number > 0, e.g. --lr 3e-4")
    ckpt = out if out.suffix else out.with_suffix(".pt")  # where model.save writes --out
    resume = None
    if args.resume is not None:
        resume = ckpt if args.resume is True else Path(args.resume)
        if not resume.is_file():
            raise CLIError(
                f"--resume: no checkpoint at {str(resume)!r} (train writes one to --out after "
                "every epoch): drop --resume to start afresh"
            )
        if args.init_from:
            raise CLIError("pass --resume or --init-from, not both")
    init_from = load_model_arg(args.init_from, "--init-from") if args.init_from else None
    env = _make_env(env_id, args.env_kwarg)
    if args.data:
        if not Path(args.data).exists():
            raise CLIError(f"--data {args.data!r} does not exist: run `ccmbrl collect` first")
        ds = TransitionDataset.load(args.data)
    else:
        ds = collect(env, args.n, sampler="uniform", seed=args.seed, progress_bar=not args.quiet)
    torch.manual_seed(args.seed)
    model = model_class(args.model).for_env(env)
    env.close()
    plugins = [ControllabilityLoss(beta=args.beta, criterion=args.criterion)] if args.beta else []
    history = fit(
        model,
        ds,
        plugins=plugins,
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        tensorboard_log=args.tensorboard_log,
        tb_log_name=f"{args.model}_beta{args.beta:g}",
        init_from=init_from,
        checkpoint=ckpt,
        resume=resume,
        progress_bar=not args.quiet,
    )
    path = ckpt  # written after every epoch, with the state --resume needs
    last = {k: round(v, 4) for k, v in history[-1].items() if isinstance(v, float)}
    print(f"model written to {path}; last epoch: {json.dumps(last)}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    """``ccmbrl evaluate``: MPC cost, return, time-in-goal (and controllability) of a model."""
    from ccmbrl import evaluation as ev
    from ccmbrl.planning import StateOracle, make_planner

    env_id = check_env_id(args.env)
    check_positive(args, "horizon", "steps", "starts")
    env = _make_env(env_id, args.env_kwarg)
    protocol = ev.get_protocol(args.protocol or _default_protocol(env_id))
    if args.model == "oracle":
        model = StateOracle(env=env)
        latent_fn = ev.oracle_latent_fn(model)
    else:
        model, latent_fn = load_model_arg(args.model, "--model"), None
    horizon = args.horizon if args.horizon is not None else protocol.horizon
    planner = make_planner(args.planner, horizon=horizon, seed=args.seed)
    res = ev.evaluate_control(
        model,
        env,
        planner,
        protocol,
        latent_fn=latent_fn,
        n_starts=args.starts,
        steps=args.steps,
        state_R=args.state_r,
        seed=args.seed,
        progress_bar=not args.quiet,
    )
    report = {k: v for k, v in res.items() if not k.endswith("_per_start")}
    if args.data and args.model != "oracle":
        from ccmbrl.data import TransitionDataset

        report.update(ev.model_controllability(model, TransitionDataset.load(args.data)))
    report = {"protocol": protocol.name, "planner": args.planner, "horizon": horizon, **report}
    print(json.dumps(report, indent=1))
    return 0


def _default_protocol(env_id: str) -> str:
    from ccmbrl.sweep import make_config

    return make_config(env_id).eval_protocol


def cmd_sweep(args: argparse.Namespace) -> int:
    """``ccmbrl sweep``: the β sweep, resumable, with its report."""
    from ccmbrl.sweep import make_config

    env_id = check_env_id(args.env)
    betas = _betas(args.betas)
    if args.seeds < 1:
        raise CLIError(f"--seeds {args.seeds} must be at least 1")
    check_positive(args, "n_train", "starts", "steps", "batch_size")
    out = check_out_dir(args.out)
    overrides = {
        "n_train": args.n_train,
        "epochs_base": args.epochs_base,
        "epochs_finetune": args.epochs_finetune,
        "n_starts": args.starts,
        "eval_steps": args.steps,
        "batch_size": args.batch_size,
        "lr": args.lr,
    }
    if args.env_kwarg is not None:
        overrides["env_kwargs"] = parse_env_kwargs(args.env_kwarg, env_id)
    if args.model_kwarg:
        overrides["model_kwargs"] = parse_env_kwargs(args.model_kwarg, env_id)
    cfg = make_config(env_id, quick=args.quick, **overrides)
    return _sweep(
        args,
        env_id,
        betas,
        out,
        seeds=args.seeds,
        protocol=args.protocol,
        backend=args.backend,
        config=cfg,
        oracle=not args.no_oracle,
    )


def cmd_compare(args: argparse.Namespace) -> int:
    """``ccmbrl compare``: MPC agent vs SB3 model-free agents (:func:`ccmbrl.compare.compare`)."""
    from ccmbrl.compare import compare

    env_id = check_env_id(args.env)
    out = check_out_dir(args.out)
    algos = [a.strip() for a in args.algos.split(",") if a.strip()] if args.algos else None
    result = compare(
        env_id,
        args.timesteps,
        algos=algos,
        tensorboard_log=str(out / "runs"),
        seed=args.seed,
        n_eval_episodes=args.episodes,
        progress_bar=not args.quiet,
        print_table=True,
    )
    result.save(out / "compare.json")
    print(f"\nwritten: {out / 'compare.json'}; TensorBoard: tensorboard --logdir {out / 'runs'}")
    return 0


# -- parser ------------------------------------------------------------------------------------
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
#: Start-state samplers of ``collect`` (:func:`ccmbrl.data.collect`).
SAMPLERS = ("uniform", "rollout")
#: What each subcommand's torch threads are for (see :mod:`ccmbrl.threads`).
_THREAD_WORK = {"train": "fit", "evaluate": "plan", "collect": "plan", "compare": "plan"}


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

    def env_args(sp: argparse.ArgumentParser, required: bool = True) -> None:
        sp.add_argument("--env", required=required, default=DEMO_ENV, help="pixel env id")
        sp.add_argument(
            "--env-kwarg",
            action="append",
            metavar="KEY=VALUE",
            help="gym.make argument, repeatable (default: the sweep preset, e.g. dt=0.1)",
        )

    sp = add("demo", cmd_demo, "quick pendulum study: β = 0 vs β = 0.5 (a few minutes on 2 cores)")
    sp.add_argument("--out", default="demo_out", help="output folder")
    sp.add_argument("--workers", type=int, default=None, help="parallel workers (default: CPUs)")
    sp.add_argument(
        "--fresh", action="store_true", help="recompute cached results of other settings"
    )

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
        default="E2C",
        type=MODEL_NAMES.canonical,
        choices=MODEL_NAMES,
        metavar="MODEL",
        help="registered world model, any case: %(choices)s",
    )
    sp.add_argument("--beta", type=float, default=0.0, help="controllability weight β ≥ 0")
    sp.add_argument(
        "--criterion",
        default="log_det",
        choices=["log_det", "log_min_eig"],
        help="what the regulariser raises: ln det W (all directions) or ln λmin W (the weakest)",
    )
    sp.add_argument("--epochs", type=int, default=20, help="passes over the dataset")
    sp.add_argument("--batch-size", type=int, default=256, help="minibatch size")
    sp.add_argument("--lr", type=float, default=3e-4, help="Adam learning rate")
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
        default="cem",
        type=str.lower,
        choices=PLANNER_NAMES,
        metavar="PLANNER",
        help="planner: %(choices)s",
    )
    sp.add_argument("--horizon", type=int, help="planning horizon (default: the protocol's)")
    sp.add_argument("--starts", type=int, help="start states (default: the protocol's)")
    sp.add_argument("--steps", type=int, help="steps per episode (default: the protocol's)")
    sp.add_argument("--state-r", type=float, default=0.01, help="action weight of the true cost")
    sp.add_argument("--data", help="dataset for ln det W / ln λmin W")
    sp.add_argument("--seed", type=int, default=0, help="seed of the start states and planner")

    sp = add("sweep", cmd_sweep, "β sweep: train and evaluate one model per (β, seed); resumable")
    env_args(sp)
    sp.add_argument(
        "--betas", default="0,0.0005,0.005,0.05,0.5,0.7,0.9,1,5", help="comma-separated β list"
    )
    sp.add_argument("--seeds", type=int, default=3, help="number of seeds")
    sp.add_argument(
        "--protocol",
        default="finetune",
        choices=["finetune", "scratch"],
        help="finetune every β from one β = 0 base model per seed (the paper's), or train each "
        "from scratch",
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

    sp = add("compare", cmd_compare, "MPC agent vs Stable-Baselines3 agents on one env")
    env_args(sp, required=False)
    sp.add_argument("--algos", help="comma-separated, e.g. MPC,PPO,SAC (default: per env)")
    sp.add_argument("--timesteps", type=int, default=20_000, help="env steps per agent")
    sp.add_argument("--episodes", type=int, default=5, help="evaluation episodes per agent")
    sp.add_argument("--seed", type=int, default=0, help="seed of every agent and evaluation")
    sp.add_argument("--out", default="compare_out", help="output folder")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ccmbrl`` console script.

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: exit code (0 success, 2 bad input, 130 interrupted)
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CLIError as err:
        parser.exit(2, f"ccmbrl {args.command}: error: {err}\n")
    except (ValueError, TypeError, FileNotFoundError) as err:
        if os.environ.get("CCMBRL_TRACEBACK"):  # for debugging the library itself
            raise
        parser.exit(2, f"ccmbrl {args.command}: error: {err}\n")
    except KeyboardInterrupt:
        hint = " (rerun the same command to resume)" if args.command in ("sweep", "demo") else ""
        print(f"\nccmbrl {args.command}: interrupted{hint}", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
