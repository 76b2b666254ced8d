"""Issue 18, the planner regime: a finished sweep's models scored again with another planner.

Sampling planners (iCEM) use the model only through its rollouts; a gradient planner such as iLQR
uses its local linearisation ``A(z), B(z)`` — exactly what the controllability regulariser shapes.
This re-scores every saved (β, seed) model of a sweep folder with the planner given
(:func:`ccmbrl.sweep.rescore`: no training, results cached under ``OUT/rescored/``), then prints
the paired analysis against β = 0 of the same seed (:func:`ccmbrl.report.paired_summary`).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/experiments/replan_sweep.py sweeps/paper_n3000 \\
        --planner ilqr --planner-kwargs '{"horizon": 20}' --betas 0,0.05 --seeds 0-9

``--protocol pendulum-upright`` scores them on balancing from nudged starts instead, where the
local model near the goal decides.

``--planner`` may be given more than once (e.g. ``--planner ilqr --planner icem``): each is
scored and printed in turn, and ``--figure`` draws one panel per planner.

Several processes may share the work (``--seeds 0-4`` and ``--seeds 5-9``); a last call over all
seeds then only reads the cache.
"""

import argparse
import json
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from ccmbrl.report import paired_summary, paired_table, plot_paired  # noqa: E402
from ccmbrl.sweep import parse_betas, rescore  # noqa: E402


def seed_range(text: str) -> list[int]:
    """``"0-9"`` or ``"0,3,5"`` as a list of seeds."""
    if "-" in text:
        lo, hi = text.split("-", 1)
        return list(range(int(lo), int(hi) + 1))
    return [int(s) for s in text.split(",") if s.strip()]


p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("sweep", help="a finished sweep folder")
p.add_argument("--planner", action="append", help="planner name, repeatable (default: ilqr)")
p.add_argument("--planner-kwargs", type=json.loads, default={}, help="JSON object")
p.add_argument("--protocol", help="another evaluation protocol (e.g. pendulum-upright)")
p.add_argument("--betas", default=None, help="comma-separated (default: every finished β)")
p.add_argument("--seeds", default=None, help="e.g. 0-9 or 0,2,4 (default: every finished seed)")
p.add_argument("--figure", help="PNG of the paired time-in-goal differences")
args = p.parse_args()
torch.set_num_threads(1)

panels = {}
for planner in args.planner or ["ilqr"]:
    rows = rescore(
        args.sweep,
        betas=None if args.betas is None else parse_betas(args.betas),
        seeds=None if args.seeds is None else seed_range(args.seeds),
        planner=planner,
        planner_kwargs=args.planner_kwargs,
        **({} if args.protocol is None else {"eval_protocol": args.protocol}),
    )
    print(f"{len(rows)} models scored with {planner} {args.planner_kwargs}")
    for r in rows:
        print(f"  β {r['beta']:g} seed {r['seed']}: time in goal {r['time_in_goal']:.3f}, "
              f"return {r['return']:.1f} ({r['eval_s']:.0f} s)")  # fmt: skip
    for metric in ("time_in_goal", "return"):
        summary = paired_summary(rows, metric)
        if metric == "time_in_goal":
            panels[planner] = summary
        print(f"\n{planner}, {metric}, paired against β = 0:\n")
        print(paired_table(summary, metric))
if args.figure:
    print(plot_paired(panels, args.figure))
