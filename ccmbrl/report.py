"""Reports of β sweeps: statistics over seeds, results.csv, summary.md, beta_sweep.png, strip.png.

:func:`ccmbrl.sweep.run_sweep` calls :func:`write_report` at the end of a sweep; the functions are
re-exported by :mod:`ccmbrl.sweep`. Data flows one way: this module does not import the sweep.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ccmbrl._atomic import atomic_write_text

if TYPE_CHECKING:  # annotations only: no import of the sweep at run time
    from ccmbrl.sweep import SweepConfig


# ---------------------------------------------------------------------------------------------
# Helpers the sweep uses too: cell names, the env of a config
# ---------------------------------------------------------------------------------------------
def _tag(beta: float) -> str:
    return f"beta{beta:g}"


def _make_env(cfg: SweepConfig):
    import gymnasium as gym

    import ccmbrl  # noqa: F401  (registers the ccmbrl/ ids in a fresh worker)

    return gym.make(cfg.env_id, **cfg.env_kwargs)


def write_json(path: Path, obj: Any) -> Path:
    """Write JSON atomically (temporary file in the same folder, then rename).

    :param path: destination
    :param obj: JSON-serialisable object
    :return: the path
    """
    return atomic_write_text(path, json.dumps(obj, indent=1, allow_nan=True))


# ---------------------------------------------------------------------------------------------
# Statistics and tables
# ---------------------------------------------------------------------------------------------
def mean_ci(values: Sequence[float], level: float = 0.95) -> tuple[float, float]:
    """Mean and half-width of its t-based confidence interval (``nan`` half-width for n < 2).

    :param values: samples
    :param level: confidence level
    :return: ``(mean, half_width)``
    """
    from scipy import stats

    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan
    if x.size < 2:
        return float(x.mean()), math.nan
    half = stats.t.ppf(0.5 + level / 2, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size)
    return float(x.mean()), float(half)


def summarize(rows: Sequence[dict], metrics: Sequence[str] = ()) -> list[dict]:
    """Per-β means with 95% CIs, plus the paired (same seed) difference to β = 0.

    ``mpc_cost_rel`` is the paired relative change of the MPC cost in percent,
    ``100·(c_β − c_0)/c_0`` per seed, averaged over seeds (the paper's figure 2).

    :param rows: result rows (``beta``, ``seed``, metrics)
    :param metrics: metrics to summarise (default: the headline ones)
    :return: one dict per β: ``n``, ``<metric>`` / ``<metric>_ci`` and ``<metric>_diff`` /
        ``<metric>_diff_ci``
    """
    metrics = list(metrics) or [
        "mpc_cost", "return", "time_in_goal", "log_det_W", "log_min_eig_W",
        "pred_error_1", "pred_error_10", "pred_error_20",
    ]  # fmt: skip
    ref = {r["seed"]: r for r in rows if r["beta"] == 0.0}
    out = []
    for beta in sorted({r["beta"] for r in rows}):
        group = [r for r in rows if r["beta"] == beta]
        entry: dict[str, Any] = {"beta": beta, "n": len(group)}
        for m in metrics:
            entry[m], entry[f"{m}_ci"] = mean_ci([r.get(m, math.nan) for r in group])
            paired = [(r.get(m, math.nan), ref[r["seed"]].get(m, math.nan)) for r in group
                      if r["seed"] in ref]  # fmt: skip
            entry[f"{m}_diff"], entry[f"{m}_diff_ci"] = mean_ci([a - b for a, b in paired])
        costs = [(r["mpc_cost"], ref[r["seed"]]["mpc_cost"]) for r in group if r["seed"] in ref]
        entry["mpc_cost_rel"], entry["mpc_cost_rel_ci"] = mean_ci(
            [100.0 * (c - c0) / c0 for c, c0 in costs if c0]
        )
        out.append(entry)
    return out


def _fmt(mean: float, half: float, digits: int = 3) -> str:
    if not math.isfinite(mean):
        return "n/a"
    text = f"{mean:.{digits}g}"
    return text if not math.isfinite(half) else f"{text} ± {half:.2g}"


def summary_table(summary: Sequence[dict]) -> str:
    """The headline table as Markdown (the table ``ccmbrl sweep`` and ``ccmbrl demo`` print).

    :param summary: output of :func:`summarize`
    :return: a Markdown table
    """
    head = ["β", "n", "MPC cost", "Δ cost vs β=0 (paired)", "Δ cost %", "time in goal",
            "ln det W", "ln λmin W", "pred BCE k=1", "k=10", "k=20"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for e in summary:
        cells = [f"{e['beta']:g}", str(e["n"]), _fmt(e["mpc_cost"], e["mpc_cost_ci"], 4),
                 _fmt(e["mpc_cost_diff"], e["mpc_cost_diff_ci"]),
                 _fmt(e["mpc_cost_rel"], e["mpc_cost_rel_ci"]),
                 _fmt(e["time_in_goal"], e["time_in_goal_ci"]),
                 _fmt(e["log_det_W"], e["log_det_W_ci"]),
                 _fmt(e["log_min_eig_W"], e["log_min_eig_W_ci"]),
                 _fmt(e["pred_error_1"], math.nan), _fmt(e["pred_error_10"], math.nan),
                 _fmt(e["pred_error_20"], math.nan)]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_csv(rows: Sequence[dict], path: str | os.PathLike) -> Path:
    """``results.csv``: one row per (β, seed), columns in a stable order, written atomically.

    :param rows: result rows
    :param path: destination
    :return: the path
    """
    first = ["beta", "seed", "mpc_cost", "return", "time_in_goal", "log_det_W", "log_min_eig_W"]
    rest = sorted({k for r in rows for k in r} - set(first),
                  key=lambda k: (k.rsplit("_", 1)[0], int(k.rsplit("_", 1)[1])
                                 if k.rsplit("_", 1)[-1].isdigit() else -1, k))  # fmt: skip
    import io

    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=first + rest, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    return atomic_write_text(Path(path), buf.getvalue())


def plot_beta_sweep(summary: Sequence[dict], path: str | os.PathLike, title: str = "") -> Path:
    """Figure 2 of the paper: relative MPC cost (%) vs β with its 95% CI band, ln λ_min W on a
    second axis. β is on a symmetric-log axis so that β = 0 shows.

    :param summary: output of :func:`summarize`
    :param path: PNG to write (atomically)
    :param title: figure title
    :return: the path
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ccmbrl.evaluation import save_figure

    b = np.array([e["beta"] for e in summary])
    rel = np.array([e["mpc_cost_rel"] for e in summary])
    rel_ci = np.nan_to_num(np.array([e["mpc_cost_rel_ci"] for e in summary]))
    lam = np.array([e["log_min_eig_W"] for e in summary])
    lam_ci = np.nan_to_num(np.array([e["log_min_eig_W_ci"] for e in summary]))
    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.plot(b, rel, "o-", color="tab:red", label="MPC cost change (%)")
    ax.fill_between(b, rel - rel_ci, rel + rel_ci, color="tab:red", alpha=0.2)
    ax.axhline(0.0, color="gray", lw=0.8)
    ax.set_xscale("symlog", linthresh=max(1e-5, min([x for x in b if x > 0], default=1e-2) / 2))
    ax.set_xlabel("β")
    ax.set_ylabel("MPC cost change vs β = 0 (%)", color="tab:red")
    ax2 = ax.twinx()
    ax2.plot(b, lam, "s--", color="tab:blue", label="ln λmin W")
    ax2.fill_between(b, lam - lam_ci, lam + lam_ci, color="tab:blue", alpha=0.15)
    ax2.set_ylabel("ln λmin(W)", color="tab:blue")
    ax.set_title(title or "β sweep (mean, 95% CI over seeds)", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def write_report(
    rows: Sequence[dict],
    out: str | os.PathLike,
    *,
    cfg: SweepConfig,
    protocol: str = "finetune",
    strip_beta: float | None = None,
    oracle: dict | None = None,
    wall_s: float | None = None,
) -> dict[str, Path]:
    """Write results.csv, summary.md, beta_sweep.png and strip.png for the finished rows.

    :param rows: result rows
    :param out: the sweep folder
    :param cfg: the sweep config
    :param protocol: ``"finetune"`` or ``"scratch"``
    :param strip_beta: β > 0 of the strip's constrained column (default: nearest to 0.5)
    :param oracle: :func:`oracle_result`, shown as a reference line
    :param wall_s: wall time of this run, reported
    :return: the paths written, by name
    """
    from ccmbrl import evaluation as ev
    from ccmbrl.models import WorldModel

    out = Path(out)
    paths = {"results": write_csv(rows, out / "results.csv")}
    summary = summarize(rows)
    if len(summary) > 1:
        paths["figure"] = plot_beta_sweep(summary, out / "beta_sweep.png", title=cfg.env_id)
    seeds = sorted({r["seed"] for r in rows})
    positive = sorted({r["beta"] for r in rows if r["beta"] > 0})
    if strip_beta is None and positive:
        strip_beta = min(positive, key=lambda b: abs(math.log(b / 0.5)))
    if seeds and strip_beta is not None:
        mdir = out / "models" / f"seed{seeds[0]}"
        files = {f"β = {strip_beta:g}": mdir / f"{_tag(strip_beta)}.pt", "β = 0": mdir / "beta0.pt"}
        if all(p.exists() for p in files.values()):
            env = _make_env(cfg)
            models = {k: WorldModel.load(p).eval() for k, p in files.items()}
            title = f"{cfg.env_id}, seed {seeds[0]}"
            with contextlib.suppress(ValueError):  # an env that ends before t9 gets no strip
                paths["strip"] = ev.prediction_strip(env, models, out / "strip.png", title=title)
            env.close()
    lines = [
        f"# β sweep: {cfg.env_id} ({protocol})",
        "",
        f"{len(rows)} cells, seeds {seeds}; mean ± 95% CI half-width (t, over seeds); "
        "Δ columns are paired differences to β = 0 of the same seed.",
        "",
        summary_table(summary),
        "",
    ]
    if oracle:
        lines += [
            f"StateOracle (true-state latent, same planner and protocol `{cfg.eval_protocol}`): "
            f"MPC cost {oracle['mpc_cost']:.4g}, time in goal {oracle['time_in_goal']:.3g}, "
            f"return {oracle['return']:.4g}.",
            "",
        ]
    budget = {k: v for k, v in dataclasses.asdict(cfg).items() if k != "env_id"}
    lines += ["Budget and settings: `" + json.dumps(budget) + "`", ""]
    if wall_s is not None:
        lines += [f"Wall time of this run: {wall_s:.0f} s.", ""]
    paths["summary"] = atomic_write_text(out / "summary.md", "\n".join(lines))
    return paths
