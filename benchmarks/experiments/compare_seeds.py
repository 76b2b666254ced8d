"""Summarise ``ccmbrl compare`` runs made once per seed: per agent, the IQM of the final evaluation
episodes, the IQM of the seed means with its bootstrap interval, the worst seed and the training
seconds; at equal env steps (each curve point) and at equal wall time (every agent's curve read at
the longest training time of the agent named by ``--at-seconds-of``, when all its seeds had
finished), and one figure of the
evaluation curves against env steps and training seconds (``ccmbrl.compare.plot_eval_curves``).

python benchmarks/experiments/compare_seeds.py out/s*/compare.json --at-seconds-of MPC \
    --figure docs/figures/comparison_pixel_pendulum_seeds.png
"""

import argparse
import math

from ccmbrl.compare import ComparisonResult, plot_eval_curves, summarise_seeds
from ccmbrl.stats import iqm_ci


def _ci(point_low_high: tuple[float, float, float]) -> str:
    point, low, high = point_low_high
    return f"{point:.1f} [{low:.1f}, {high:.1f}]" if math.isfinite(low) else f"{point:.1f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", nargs="+", help="one compare.json per seed")
    parser.add_argument(
        "--at-seconds-of",
        default=None,
        help="agent whose longest training time to read every curve at",
    )
    parser.add_argument("--figure", default=None, help="write the evaluation curves here")
    args = parser.parse_args()

    results = [ComparisonResult.load(path) for path in args.results]
    summary = summarise_seeds(results)
    at = None
    if args.at_seconds_of is not None:
        if args.at_seconds_of not in summary:
            parser.error(f"--at-seconds-of {args.at_seconds_of!r}: agents are {sorted(summary)}")
        at = max(summary[args.at_seconds_of]["train_seconds"])
        summary = summarise_seeds(results, at_seconds=at)

    print(f"{results[0].env_id}, {len(results)} runs\n")
    print("| agent | seeds | env steps | IQM of the episodes | IQM of the seed means [95% CI] "
          "| worst seed | train s (median, range) |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for algo, s in summary.items():
        secs = s["train_seconds"]
        print(
            f"| {algo} | {s['seeds']} | {'/'.join(map(str, s['timesteps']))} | "
            f"{s['iqm_episodes']:.1f} | {_ci(s['iqm_seed_means'])} | {s['worst_seed']:.1f} | "
            f"{s['median_train_seconds']:.0f} ({min(secs):.0f}–{max(secs):.0f}) |"
        )
    # equal env steps: each curve point, the IQM of the seed means at that step count
    print("\nequal env steps (curve points; IQM of the seed means [95% CI]):\n")
    for algo, rows in _by_algo_curves(results).items():
        cells = [f"{steps}: {_ci(iqm_ci(means))}" for steps, means in sorted(rows.items())]
        print(f"- {algo}: " + "; ".join(cells))
    if at is not None:
        print(f"\nequal wall time ({at:.0f} s of training, {args.at_seconds_of}'s slowest seed):\n")
        for algo, s in summary.items():
            a = s["at_seconds"]
            steps = [t for t in a["timesteps"] if t]
            reached = f"{min(steps)}–{max(steps)} steps" if steps else "no evaluation by then"
            print(f"- {algo}: IQM of the seed means {_ci(a['iqm_seed_means'])} ({reached})")
    if args.figure:
        plot_eval_curves(results, args.figure)
        print(f"\nwritten: {args.figure}")


def _by_algo_curves(results) -> dict[str, dict[int, list[float]]]:
    out: dict[str, dict[int, list[float]]] = {}
    for result in results:
        for row in result.rows:
            for point in row.get("curve") or [row]:
                out.setdefault(row["algo"], {}).setdefault(int(point["timesteps"]), []).append(
                    float(point["mean_return"])
                )
    return out


if __name__ == "__main__":
    main()
