"""Run every benchmarks/bench_*.py, then print one summary table from benchmarks/results/*.json.

    .venv/bin/python benchmarks/run_all.py [--quick] [--only envs,data]

Each benchmark runs in its own process (so one failing does not stop the others) and writes its
own JSON; a benchmark's JSON may carry a ``summary`` list of ``{name, value, unit, target, ok}``
rows, otherwise its top-level numeric ``results`` are shown. Exits non-zero if any benchmark
failed to run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"


def summary_rows(topic: str, data: dict) -> list[tuple[str, str, str, str]]:
    """(benchmark, figure, value, target/ok) rows of one results JSON."""
    rows = []
    for item in data.get("summary") or []:
        value = item.get("value")
        shown = (
            f"{value:.4g} {item.get('unit', '')}".strip()
            if isinstance(value, float)
            else str(value)
        )
        target = str(item.get("target", ""))
        if "ok" in item:
            target = f"{target} {'ok' if item['ok'] else 'MISSED'}".strip()
        rows.append((topic, str(item.get("name", "")), shown, target))
    if not rows:
        results = data.get("results", data)
        if isinstance(results, dict):
            for key, value in results.items():
                if isinstance(value, (int, float)) and not isinstance(value, bool):
                    rows.append((topic, key, f"{value:.4g}", ""))
    return rows


def main() -> int:
    """Run the benchmarks; return the process exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="pass --quick to every benchmark")
    parser.add_argument("--only", default="", help="comma-separated topics, e.g. envs,data")
    args = parser.parse_args()
    wanted = {t for t in args.only.split(",") if t}
    scripts = sorted(HERE.glob("bench_*.py"))
    if wanted:
        scripts = [s for s in scripts if s.stem.removeprefix("bench_") in wanted]
    failed = []
    for script in scripts:
        cmd = [sys.executable, str(script)] + (["--quick"] if args.quick else [])
        print(f"=== {script.name} {'--quick' if args.quick else ''}", flush=True)
        start = time.perf_counter()
        done = subprocess.run(cmd, cwd=HERE.parent)
        print(f"=== {script.name}: exit {done.returncode} in {time.perf_counter() - start:.1f} s")
        if done.returncode != 0:
            failed.append(script.name)

    rows = []
    for script in scripts:
        topic = script.stem.removeprefix("bench_")
        path = RESULTS / f"{topic}.json"
        if path.is_file():
            try:
                rows += summary_rows(topic, json.loads(path.read_text()))
            except (json.JSONDecodeError, TypeError, AttributeError) as e:
                rows.append((topic, f"unreadable {path.name}: {e}", "", ""))
        else:
            rows.append((topic, "no results written", "", ""))
    if rows:
        widths = [max(len(r[i]) for r in rows + [("benchmark", "figure", "value", "target")])
                  for i in range(4)]  # fmt: skip
        header = ("benchmark", "figure", "value", "target")
        print()
        for row in [header] + rows:
            print("  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip())
    if failed:
        print(f"\nfailed: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
