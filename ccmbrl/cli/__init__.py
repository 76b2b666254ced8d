"""The ``ccmbrl`` command line: ``demo | run | collect | train | evaluate | sweep | compare``.

Each subcommand is a thin layer over a library function (:func:`ccmbrl.sweep.run_sweep`,
:func:`ccmbrl.experiment.run`, :func:`ccmbrl.data.collect`, :func:`ccmbrl.training.fit`,
:mod:`ccmbrl.evaluation`, :func:`ccmbrl.compare.compare`). Input a user can fix (an unknown
env id, a bad β list, an unwritable output folder) ends with a one-line message and exit
code 2, never a traceback.
Env ids with a sweep preset (:data:`ccmbrl.sweep.PRESETS`) get that preset's env settings by
default (the pendulum: the paper's ``dt=0.1``), so ``collect``, ``train``, ``evaluate`` and
``sweep`` agree.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence

from ccmbrl.cli.args import (
    CLIError,
    check_env_id,
    check_out_dir,
    check_out_file,
    check_positive,
    load_model_arg,
    parse_env_kwargs,
)
from ccmbrl.cli.commands import (
    DEMO_ENV,
    cmd_collect,
    cmd_compare,
    cmd_demo,
    cmd_evaluate,
    cmd_run,
    cmd_sweep,
    cmd_train,
    eval_config,
)
from ccmbrl.cli.parser import MODEL_NAMES, PLANNER_NAMES, SAMPLERS, build_parser

__all__ = [
    "DEMO_ENV",
    "MODEL_NAMES",
    "PLANNER_NAMES",
    "SAMPLERS",
    "CLIError",
    "build_parser",
    "check_env_id",
    "check_out_dir",
    "check_out_file",
    "check_positive",
    "cmd_collect",
    "cmd_compare",
    "cmd_demo",
    "cmd_evaluate",
    "cmd_run",
    "cmd_sweep",
    "cmd_train",
    "eval_config",
    "load_model_arg",
    "main",
    "parse_env_kwargs",
]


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
