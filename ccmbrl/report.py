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
from ccmbrl.stats import REPS, bootstrap_paired, improvement_per_row, iqm_ci, iqm_per_row

__all__ = [
    "EPISODE_METRICS",
    "SEED_METRICS",
    "paired_summary",
    "paired_table",
    "plot_beta_sweep",
    "plot_paired",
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


def _paired_stats(mats: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Vectorised over resamples: mean and IQM change of ``x`` vs ``ref``, P(x better than ref).

    ``x`` and ``ref`` are oriented so that larger is better (a cost is passed negated).
    """
    x, ref = mats["x"], mats["ref"]
    r = x.shape[0]
    return {
        "mean_diff": (x - ref).reshape(r, -1).mean(axis=1),
        "iqm_diff": iqm_per_row(x) - iqm_per_row(ref),
        "p_improve": improvement_per_row(-x, -ref),
    }


def _seed_mean(mats: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {"v": mats["x"].reshape(mats["x"].shape[0], -1).mean(axis=1)}


def _verdict(lo: float, hi: float) -> str:
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return "cannot tell"
    return "helps" if lo > 0 else "hurts" if hi < 0 else "cannot tell"


def paired_summary(
    rows: Sequence[dict],
    metric: str = "time_in_goal",
    *,
    higher_is_better: bool = True,
    level: float = 0.95,
    reps: int = REPS,
    seed: int = 0,
) -> list[dict]:
    """Per β, the change of an episode metric against β = 0 of the same seed and start state.

    Only seeds that have both the β and β = 0 (with the same number of start states) are used.
    Per β > 0: ``mean_diff`` (the mean over episodes of ``x_β − x_0``), ``iqm_diff``
    (``IQM_β − IQM_0`` over episodes) and ``p_improve`` (the probability that an episode under β
    is better than its β = 0 twin, ties ½), each with a two-level paired percentile bootstrap
    interval (seeds, then start states within seeds: :func:`ccmbrl.stats.bootstrap_paired`);
    ``seed_iqm_diff``: the IQM over seeds of each seed's mean difference, with a bootstrap over
    seeds; ``seeds_better`` / ``seeds_worse``: the seeds whose mean moved either way;
    ``verdict``: ``"helps"`` (the interval of ``mean_diff`` lies on the better side of 0),
    ``"hurts"`` (on the worse side) or ``"cannot tell"``. Per-model metrics
    (``log_det_W``, ``log_min_eig_W``) get their mean over the same seeds (``<m>``) and the mean
    paired change (``<m>_diff``) with a bootstrap interval over seeds. Every row, β = 0 included,
    has ``n`` (seeds), ``episodes`` and ``mean`` (of the metric, with its interval).

    :param rows: result rows with ``beta``, ``seed`` and ``<metric>_per_start`` lists
    :param metric: an episode metric (e.g. ``"time_in_goal"``, ``"return"``, ``"mpc_cost"``)
    :param higher_is_better: ``False`` for a cost (then "better" means lower; differences are
        still reported as ``x_β − x_0``)
    :param level: confidence level
    :param reps: bootstrap resamples
    :param seed: seed of the resampling
    :return: one dict per β, sorted by β
    """
    sign = 1.0 if higher_is_better else -1.0
    ref_rows = {r["seed"]: r for r in rows if r["beta"] == 0.0}
    out = []
    for beta in sorted({r["beta"] for r in rows}):
        group = sorted((r for r in rows if r["beta"] == beta and r["seed"] in ref_rows),
                       key=lambda r: r["seed"])  # fmt: skip
        mine = _episodes(group, metric) if group else None
        ref = _episodes([ref_rows[r["seed"]] for r in group], metric) if group else None
        nan3 = (math.nan,) * 3
        entry: dict[str, Any] = {"beta": beta, "metric": metric, "n": len(group),
                                 "seeds": [r["seed"] for r in group]}  # fmt: skip
        if mine is None or ref is None or mine.shape != ref.shape:
            entry["verdict"] = "cannot tell"
            out.append(entry)
            continue
        entry["episodes"] = int(mine.size)
        kw = {"level": level, "reps": reps, "seed": seed}
        m = bootstrap_paired({"x": mine}, _seed_mean, **kw)["v"]
        entry["mean"], entry["mean_lo"], entry["mean_hi"] = m
        for key in ("log_det_W", "log_min_eig_W"):
            vals = np.array([[r.get(key, math.nan)] for r in group], dtype=np.float64)
            refs = np.array([[ref_rows[r["seed"]].get(key, math.nan)] for r in group])
            entry[key] = float(np.nanmean(vals)) if np.isfinite(vals).any() else math.nan
            if beta != 0.0 and np.isfinite(vals - refs).all():
                d = bootstrap_paired({"x": vals - refs}, _seed_mean, **kw)["v"]
                entry[f"{key}_diff"], entry[f"{key}_diff_lo"], entry[f"{key}_diff_hi"] = d
        if beta == 0.0:
            entry["verdict"] = "reference"
            out.append(entry)
            continue
        stats = bootstrap_paired({"x": sign * mine, "ref": sign * ref}, _paired_stats, **kw)
        for key in ("mean_diff", "iqm_diff"):
            est, lo, hi = stats[key]
            # back to x_β − x_0 (for a cost the better side is negative; the bounds swap)
            lo, hi = (lo, hi) if sign > 0 else (-hi, -lo)
            entry[key], entry[f"{key}_lo"], entry[f"{key}_hi"] = sign * est, lo, hi
        entry["p_improve"], entry["p_improve_lo"], entry["p_improve_hi"] = stats["p_improve"]
        per_seed = (mine - ref).mean(axis=1)
        entry["seed_diffs"] = [float(x) for x in per_seed]
        entry["seed_iqm_diff"], entry["seed_iqm_diff_lo"], entry["seed_iqm_diff_hi"] = (
            iqm_ci(list(per_seed), level=level, reps=reps, seed=seed) if per_seed.size else nan3
        )
        entry["seeds_better"] = int(np.sum(sign * per_seed > 0))
        entry["seeds_worse"] = int(np.sum(sign * per_seed < 0))
        entry["verdict"] = _verdict(*stats["mean_diff"][1:])  # oriented: > 0 is better
        out.append(entry)
    return out


def paired_table(summary: Sequence[dict], metric: str = "") -> str:
    """:func:`paired_summary` as a Markdown table (values with their 95 % intervals).

    :param summary: output of :func:`paired_summary`
    :param metric: the metric's name for the headers (default: the summary's)
    :return: a Markdown table
    """
    name = metric or (summary[0].get("metric", "x") if summary else "x")
    head = ["β", "n", "episodes", f"mean {name}", "mean Δ vs β=0 (paired)", "IQM Δ",
            "seed-IQM of Δ", "P(better than β=0)", "seeds better / worse", "ln det W",
            "ln λmin W", "Δ ln λmin W", "verdict"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for e in summary:
        ref = e["beta"] == 0.0
        dash = "reference" if ref else None
        sb = "—" if ref else f"{e.get('seeds_better', 0)} / {e.get('seeds_worse', 0)}"
        cells = [f"{e['beta']:g}", str(e["n"]), str(e.get("episodes", "n/a")),
                 _cell(e, "mean"), dash or _cell(e, "mean_diff"), dash or _cell(e, "iqm_diff"),
                 dash or _cell(e, "seed_iqm_diff"), dash or _cell(e, "p_improve", 2), sb,
                 _fmt(e.get("log_det_W", math.nan)), _fmt(e.get("log_min_eig_W", math.nan)),
                 dash or _cell(e, "log_min_eig_W_diff"),
                 "—" if ref else f"**{e.get('verdict', 'cannot tell')}**"]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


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


def plot_paired(
    panels: Mapping[str, Sequence[dict]],
    path: str | os.PathLike,
    title: str = "",
    ylabel: str = "Δ time in goal vs β = 0 (paired)",
) -> Path:
    """Paired changes against β = 0 with their 95 % intervals, one series per panel entry.

    :param panels: label → output of :func:`paired_summary` (e.g. one per dataset size)
    :param path: PNG to write (atomically)
    :param title: figure title
    :param ylabel: y-axis label
    :return: the path
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ccmbrl.evaluation.figures import save_figure

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    betas = sorted({e["beta"] for entries in panels.values() for e in entries if e["beta"] > 0})
    pos = {b: i for i, b in enumerate(betas)}
    width = 0.6 / max(1, len(panels))
    for k, (label, entries) in enumerate(panels.items()):
        es = [e for e in entries if e["beta"] > 0 and math.isfinite(e.get("mean_diff", math.nan))]
        if not es:
            continue
        x = np.array([pos[e["beta"]] for e in es]) + (k - (len(panels) - 1) / 2) * width
        mid = np.array([e["mean_diff"] for e in es])
        err = np.clip(
            np.vstack(
                [
                    mid - np.array([e["mean_diff_lo"] for e in es]),
                    np.array([e["mean_diff_hi"] for e in es]) - mid,
                ]
            ),
            0,
            None,
        )
        n = max(e["n"] for e in es)
        ax.errorbar(x, mid, yerr=err, fmt="o", capsize=4, label=f"{label} (n = {n} seeds)")
    ax.axhline(0.0, color="gray", lw=0.8)
    ax.set_xticks(range(len(betas)))
    ax.set_xticklabels([f"{b:g}" for b in betas])
    ax.set_xlabel("β (controllability weight)")
    ax.set_ylabel(ylabel, fontsize=9)
    ax.legend(fontsize=8, loc="best")
    stats = "mean paired difference, 95% two-level bootstrap CI"
    ax.set_title(f"{title}: {stats}" if title else stats, fontsize=9)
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
    """Write ``results.csv``, ``summary.md``, (with two β or more) ``beta_sweep.png`` and (with
    β = 0 and per-start time-in-goal) ``paired.png``, the paired differences' intervals.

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
    if any(r["beta"] > 0 for r in rows) and any(r["beta"] == 0.0 for r in rows):
        panels = {}
        for metric in ("time_in_goal", "return"):
            if not any(f"{metric}_per_start" in r for r in rows):
                continue
            panels[metric] = paired_summary(rows, metric)
            lines += [
                f"Paired against β = 0 ({metric}: x_β − x_0 on the same seed and start state; "
                "mean and IQM with two-level bootstrap 95% intervals; verdict from the interval "
                "of the mean):",
                "",
                paired_table(panels[metric], metric),
                "",
            ]
        if "time_in_goal" in panels:  # the interval figure of the claim the sweep tests
            paths["paired"] = plot_paired(
                {"time in goal": panels["time_in_goal"]}, out / "paired.png", title=title
            )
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
    if "paired" in paths:
        shown["paired Δ time in goal vs β = 0"] = paths["paired"]
    shown.update(figures or {})
    if shown:
        for name, path in shown.items():
            lines += [f"![{name}]({Path(path).name})", ""]
    paths["summary"] = atomic_write_text(out / "summary.md", "\n".join(lines))
    return paths
