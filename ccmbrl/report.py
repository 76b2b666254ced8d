"""Reports of β sweeps from their result rows: statistics, results.csv, summary.md, beta_sweep.png.

Data flows one way: :mod:`ccmbrl.sweep` computes the rows (one per (β, seed) cell) and hands them
here; this module knows nothing of the sweep's folder layout, caches or models, and never imports
:mod:`ccmbrl.sweep`. Statistics (:mod:`ccmbrl.stats`) follow rliable: interquartile means (IQM)
with 95 % percentile-bootstrap intervals and the probability of improvement over β = 0.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ccmbrl._atomic import atomic_write_text
from ccmbrl.stats import bootstrap_paired, improvement_per_row, iqm_ci, iqm_per_row

__all__ = [
    "EPISODE_METRICS",
    "SEED_METRICS",
    "plot_beta_sweep",
    "summarize",
    "summary_table",
    "write_csv",
    "write_json",
    "write_report",
]

#: Metrics measured per episode (a ``<name>_per_start`` list in each row): IQM over episodes.
EPISODE_METRICS = ("mpc_cost", "return", "time_in_goal")
#: Metrics measured once per trained model: IQM over seeds.
SEED_METRICS = ("log_det_W", "log_min_eig_W", "pred_error_1", "pred_error_10", "pred_error_20")


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write JSON atomically (temporary file in the same folder, then rename).

    :param path: destination
    :param obj: JSON-serialisable object
    :return: the path
    """
    return atomic_write_text(Path(path), json.dumps(obj, indent=1, allow_nan=True))


# ---------------------------------------------------------------------------------------------
# Statistics
# ---------------------------------------------------------------------------------------------
def _episodes(rows: Sequence[dict], metric: str) -> np.ndarray | None:
    """``(n_seeds, n_starts)`` episode values of ``rows`` (sorted by seed), or ``None`` if ragged.

    Rows without a ``<metric>_per_start`` list count as one episode (their mean).
    """
    lists = []
    for r in sorted(rows, key=lambda r: r["seed"]):
        per = r.get(f"{metric}_per_start")
        lists.append(list(per) if per else [r.get(metric, math.nan)])
    if not lists or len({len(x) for x in lists}) != 1:
        return None
    return np.asarray(lists, dtype=np.float64)


def _cost_stats(mats: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Vectorised over resamples (first axis): IQM cost, its change vs β = 0, P(improvement)."""
    out = {"mpc_cost": iqm_per_row(mats["cost"])}
    if "ref" in mats:
        ref = iqm_per_row(mats["ref"])
        with np.errstate(divide="ignore", invalid="ignore"):
            out["mpc_cost_rel"] = np.where(ref != 0, 100.0 * (out["mpc_cost"] - ref) / ref, np.nan)
        out["p_improve"] = improvement_per_row(mats["cost"], mats["ref"])
    return out


def _iqm_stat(mats: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {"v": iqm_per_row(mats["x"])}


def summarize(rows: Sequence[dict], metrics: Sequence[str] = ()) -> list[dict]:
    """Per-β IQMs with 95 % bootstrap CIs, the paired MPC cost change vs β = 0, P(improvement).

    - ``mpc_cost``: IQM over every episode (seed × start state);
    - ``mpc_cost_rel``: ``100·(IQM_β − IQM_0) / IQM_0``, in percent, on the same episodes;
    - ``p_improve``: probability that an episode under β costs less than the same (seed, start)
      episode under β = 0 (ties ½);
    - episode metrics (:data:`EPISODE_METRICS`) are IQMs over episodes, per-model metrics
      (:data:`SEED_METRICS`) IQMs over seeds.

    Intervals are percentile bootstraps: over seeds and, within seeds, start states for episode
    metrics (so one seed still gets an interval, over its start states); over seeds for per-model
    metrics (``nan`` below 2 seeds). See :mod:`ccmbrl.stats`.

    :param rows: result rows (``beta``, ``seed``, metrics, optionally ``<metric>_per_start``)
    :param metrics: further per-model metrics to summarise (default: :data:`SEED_METRICS`)
    :return: one dict per β: ``beta``, ``n`` (seeds), ``episodes``, ``<metric>`` with
        ``<metric>_lo`` / ``<metric>_hi``, ``mpc_cost_rel``, ``p_improve`` (each with ``_lo`` /
        ``_hi``) and ``cell_s`` (mean wall time of one cell, as each cell recorded it)
    """
    seed_metrics = list(metrics) or list(SEED_METRICS)
    ref_rows = {r["seed"]: r for r in rows if r["beta"] == 0.0}
    out = []
    for beta in sorted({r["beta"] for r in rows}):
        group = sorted((r for r in rows if r["beta"] == beta), key=lambda r: r["seed"])
        entry: dict[str, Any] = {"beta": beta, "n": len(group)}
        # MPC cost, paired with β = 0 on the seeds both have
        paired = [r for r in group if r["seed"] in ref_rows]
        cost = _episodes(group, "mpc_cost")
        ref = _episodes([ref_rows[r["seed"]] for r in paired], "mpc_cost") if paired else None
        mine = _episodes(paired, "mpc_cost") if paired else None
        stats: dict[str, tuple[float, float, float]] = {}
        if cost is not None:
            entry["episodes"] = int(cost.size)
            stats.update(bootstrap_paired({"cost": cost}, _cost_stats))
        if ref is not None and mine is not None and ref.shape == mine.shape:
            both = bootstrap_paired({"cost": mine, "ref": ref}, _cost_stats)
            stats["mpc_cost_rel"], stats["p_improve"] = both["mpc_cost_rel"], both["p_improve"]
        for key in ("mpc_cost", "mpc_cost_rel", "p_improve"):
            entry[key], entry[f"{key}_lo"], entry[f"{key}_hi"] = stats.get(key, (math.nan,) * 3)
        for m in EPISODE_METRICS[1:]:
            mat = _episodes(group, m)
            res = bootstrap_paired({"x": mat}, _iqm_stat) if mat is not None else {}
            entry[m], entry[f"{m}_lo"], entry[f"{m}_hi"] = res.get("v", (math.nan,) * 3)
        for m in seed_metrics:
            entry[m], entry[f"{m}_lo"], entry[f"{m}_hi"] = iqm_ci([r.get(m) for r in group])
        times = [r.get("train_s", 0.0) + r.get("eval_s", 0.0) for r in group if "train_s" in r]
        entry["cell_s"] = float(np.mean(times)) if times else math.nan
        out.append(entry)
    return out


def _fmt(mean: float, lo: float = math.nan, hi: float = math.nan, digits: int = 3) -> str:
    if mean is None or not math.isfinite(mean):
        return "n/a"
    text = f"{mean:.{digits}g}"
    if lo is None or hi is None or not (math.isfinite(lo) and math.isfinite(hi)):
        return text
    return f"{text} [{lo:.{digits}g}, {hi:.{digits}g}]"


def _seconds(x: float) -> str:
    if x is None or not math.isfinite(x):
        return "n/a"
    return f"{x:.1f}" if x < 10 else f"{x:.0f}"


def _cell(e: Mapping[str, Any], key: str, digits: int = 3) -> str:
    return _fmt(e.get(key, math.nan), e.get(f"{key}_lo"), e.get(f"{key}_hi"), digits)


def summary_table(summary: Sequence[dict]) -> str:
    """The headline table as Markdown (the table ``ccmbrl sweep`` and ``ccmbrl demo`` print).

    Each value is an IQM with its 95 % bootstrap interval in brackets.

    :param summary: output of :func:`summarize`
    :return: a Markdown table
    """
    head = ["β", "seeds", "episodes", "MPC cost", "Δ cost % vs β=0", "P(cost < β=0)",
            "time in goal", "ln det W", "ln λmin W", "pred BCE k=1", "k=10", "k=20",
            "s per cell"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for e in summary:
        ref = e["beta"] == 0.0  # the reference row: no change against itself
        cells = [f"{e['beta']:g}", str(e["n"]), str(e.get("episodes", "n/a")),
                 _cell(e, "mpc_cost", 4),
                 "reference" if ref else _cell(e, "mpc_cost_rel", 2),
                 "reference" if ref else _cell(e, "p_improve", 2),
                 _cell(e, "time_in_goal"), _cell(e, "log_det_W"), _cell(e, "log_min_eig_W"),
                 _fmt(e.get("pred_error_1", math.nan)), _fmt(e.get("pred_error_10", math.nan)),
                 _fmt(e.get("pred_error_20", math.nan)),
                 _seconds(e.get("cell_s", math.nan))]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_csv(rows: Sequence[dict], path: str | os.PathLike) -> Path:
    """``results.csv``: one row per (β, seed), scalar columns in a stable order, atomically.

    Per-start lists (``*_per_start``) and other non-scalar values are left out.

    :param rows: result rows
    :param path: destination
    :return: the path
    """
    first = ["beta", "seed", "mpc_cost", "return", "time_in_goal", "log_det_W", "log_min_eig_W"]
    scalar = {k for r in rows for k, v in r.items() if isinstance(v, (int, float, str))}
    rest = sorted(scalar - set(first),
                  key=lambda k: (k.rsplit("_", 1)[0], int(k.rsplit("_", 1)[1])
                                 if k.rsplit("_", 1)[-1].isdigit() else -1, k))  # fmt: skip
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=first + rest, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    return atomic_write_text(Path(path), buf.getvalue())


# ---------------------------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------------------------
def plot_beta_sweep(summary: Sequence[dict], path: str | os.PathLike, title: str = "") -> Path:
    """Figure 2 of the paper: MPC cost change vs β = 0 (%) and ln λ_min W, against β.

    Both with their 95 % bootstrap intervals (IQM over episodes, resp. seeds); β on a
    symmetric-log axis with a tick at every β (so β = 0 shows); a legend for both curves; the
    number of seeds and episodes in the title.

    :param summary: output of :func:`summarize`
    :param path: PNG to write (atomically)
    :param title: figure title (the seed count is appended)
    :return: the path
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ccmbrl.evaluation.figures import save_figure

    def series(key: str) -> tuple[np.ndarray, np.ndarray]:
        mid = np.array([e.get(key, math.nan) for e in summary], dtype=np.float64)
        lo = np.array([e.get(f"{key}_lo", math.nan) for e in summary], dtype=np.float64)
        hi = np.array([e.get(f"{key}_hi", math.nan) for e in summary], dtype=np.float64)
        err = np.vstack([np.nan_to_num(mid - lo), np.nan_to_num(hi - mid)])
        return mid, np.clip(err, 0.0, None)

    b = np.array([e["beta"] for e in summary], dtype=np.float64)
    rel, rel_err = series("mpc_cost_rel")
    lam, lam_err = series("log_min_eig_W")
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    h1 = ax.errorbar(b, rel, yerr=rel_err, fmt="o-", color="tab:red", capsize=3,
                     label="MPC cost change vs β = 0 (%)")  # fmt: skip
    ax.axhline(0.0, color="gray", lw=0.8)
    positive = [x for x in b if x > 0]
    ax.set_xscale("symlog", linthresh=max(1e-5, min(positive, default=1e-2) / 2))
    ax.set_xticks(b)
    ax.set_xticklabels([f"{x:g}" for x in b], rotation=45 if len(b) > 5 else 0, fontsize=8)
    ax.minorticks_off()
    ax.set_xlabel("β (controllability weight)")
    ax.set_ylabel("MPC cost change (%)", color="tab:red")
    ax2 = ax.twinx()
    h2 = ax2.errorbar(b, lam, yerr=lam_err, fmt="s--", color="tab:blue", capsize=3,
                      label="ln λmin(W)")  # fmt: skip
    ax2.set_ylabel("ln λmin(W)", color="tab:blue")
    ax.legend(handles=[h1, h2], loc="best", fontsize=8)
    seeds = max((e["n"] for e in summary), default=0)
    episodes = max((e.get("episodes", 0) for e in summary), default=0)
    plural = "s" if seeds != 1 else ""
    stats = f"IQM, 95% bootstrap CI; {seeds} seed{plural}, {episodes} episodes per β"
    ax.set_title(f"{title}: {stats}" if title else f"β sweep: {stats}", fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path)


# ---------------------------------------------------------------------------------------------
# The report
# ---------------------------------------------------------------------------------------------
def write_report(
    rows: Sequence[dict],
    out: str | os.PathLike,
    *,
    title: str,
    settings: Mapping[str, Any] | None = None,
    oracle: Mapping[str, Any] | None = None,
    run: Mapping[str, Any] | None = None,
    figures: Mapping[str, str | os.PathLike] | None = None,
) -> dict[str, Path]:
    """Write ``results.csv``, ``summary.md`` and (with two β or more) ``beta_sweep.png``.

    Only from what it is given: the rows (each with its own ``train_s`` / ``eval_s``), the
    settings that produced them, and what the caller says about the run.

    :param rows: result rows, one per (β, seed)
    :param out: folder to write into
    :param title: heading (e.g. ``"ccmbrl/PixelPendulum-v1 (finetune)"``)
    :param settings: the JSON-able settings every row was computed with (written out)
    :param oracle: a reference result (``mpc_cost``, ``time_in_goal``, ``return``), shown as such
    :param run: facts of this run: ``cells``, ``reused`` (cells taken from the cache),
        ``wall_s`` (this run's wall time), ``base_s`` (base-model training times, by seed)
    :param figures: further files to list in the summary (name → path), e.g. the strip
    :return: the paths written, by name
    """
    out = Path(out)
    rows = sorted(rows, key=lambda r: (r["beta"], r["seed"]))
    paths: dict[str, Path] = {"results": write_csv(rows, out / "results.csv")}
    summary = summarize(rows)
    if len(summary) > 1:
        paths["figure"] = plot_beta_sweep(summary, out / "beta_sweep.png", title=title)
    seeds = sorted({r["seed"] for r in rows})
    lines = [
        f"# β sweep: {title}",
        "",
        f"{len(rows)} cells, seeds {seeds}. Each value is an interquartile mean (IQM) with its 95% "
        "percentile-bootstrap interval in brackets (episode metrics over seeds and start states, "
        "per-model metrics over seeds); Δ cost % and P(cost < β=0) compare each episode with the "
        "same seed and start state at β = 0.",
        "",
        summary_table(summary),
        "",
    ]
    if oracle:
        lines += [
            "Reference (StateOracle: true-state latent, same planner and protocol): "
            f"MPC cost {oracle['mpc_cost']:.4g}, time in goal {oracle['time_in_goal']:.3g}, "
            f"return {oracle['return']:.4g}.",
            "",
        ]
    times = [(r["train_s"], r["eval_s"]) for r in rows if "train_s" in r and "eval_s" in r]
    if times:
        train, ev = (sum(t[i] for t in times) for i in (0, 1))
        lines.append(
            f"Compute, as each cell recorded it when it was computed: {train:.0f} s training + "
            f"{ev:.0f} s evaluation over {len(times)} cells."
        )
    if run:
        base = run.get("base_s") or {}
        if base:
            lines.append(
                "Base models: "
                + ", ".join(f"seed {s}: {t:.0f} s" for s, t in sorted(base.items()))
                + "."
            )
        if "cells" in run:
            reused, cells = int(run.get("reused", 0)), int(run["cells"])
            wall = run.get("wall_s")
            tail = f"; wall time {wall:.0f} s" if wall is not None else ""
            lines.append(f"Last run: {reused} of {cells} cells reused from the cache{tail}.")
    lines.append("")
    if settings is not None:
        lines += ["Settings of every cell: `" + json.dumps(dict(settings)) + "`", ""]
    shown = {"β sweep": paths["figure"]} if "figure" in paths else {}
    shown.update(figures or {})
    if shown:
        for name, path in shown.items():
            lines += [f"![{name}]({Path(path).name})", ""]
    paths["summary"] = atomic_write_text(out / "summary.md", "\n".join(lines))
    return paths
