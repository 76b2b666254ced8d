"""Issue 18: does the controllability regulariser help control on a model that controls?

The ``refit`` β sweep of FrameAE on the pendulum swing-up (``make_config(preset="frameae")``:
dt 0.1, iCEM at horizon 20 on the return objective, 10 starts × 50 steps), one torch thread,
one process; then the paired analysis of time-in-goal and return against β = 0 of the same seed
(:func:`ccmbrl.report.paired_summary`: mean and IQM of the paired differences, two-level
bootstrap 95% intervals, probability of improvement).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/experiments/regulariser_frameae.py \\
        --n-train 3000 --seeds 10 --betas 0,1e-5,1e-4,1e-3 --out sweeps/frameae_n3000

``--criterion log_min_eig`` trains the paper's code's criterion instead of ln det W (use another
``--out``). Rerun the same command to resume; ``--analyse`` only re-reads the finished cells.
"""

import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from ccmbrl.report import (  # noqa: E402
    paired_summary,
    paired_table,
    plot_paired,
    summarize,
    summary_table,
)
from ccmbrl.sweep import load_cells, make_config, parse_betas, run_sweep  # noqa: E402

p = argparse.ArgumentParser()
p.add_argument("--n-train", type=int, default=3000)
p.add_argument("--seeds", type=int, default=10)
p.add_argument("--first-seed", type=int, default=0)
p.add_argument("--betas", default="0,1e-5,1e-4,1e-3")
p.add_argument("--criterion", default="log_det", choices=["log_det", "log_min_eig"])
p.add_argument("--out", required=True)
p.add_argument(
    "--base-from",
    help="a finished sweep folder of the same preset and n_train: its datasets and base models "
    "are copied instead of retrained (a β = 0 base never trains the criterion, it only logs it; "
    "the copy's base.json records where it came from)",
)
p.add_argument("--analyse", action="store_true", help="only the analysis of finished cells")
p.add_argument(
    "--train-controllability",
    action="store_true",
    help="also ln det W / ln λmin W of every cell's model on its training latents (the cells "
    "record them on the held-out set)",
)
p.add_argument("--figure", help="PNG of the paired time-in-goal differences (plot_paired)")
args = p.parse_args()

torch.set_num_threads(1)
loss_kwargs = {} if args.criterion == "log_det" else {"criterion": args.criterion}
cfg = make_config(preset="frameae", n_train=args.n_train, loss_kwargs=loss_kwargs)
seeds = list(range(args.first_seed, args.first_seed + args.seeds))
t0 = time.perf_counter()
if args.base_from and not args.analyse:
    import shutil
    from pathlib import Path

    from ccmbrl.sweep.layout import _base_settings, settings_hash

    src, dst = Path(args.base_from), Path(args.out)
    for s in seeds:
        for split in ("train", "eval"):
            d = dst / "data" / f"{split}_seed{s}"
            if not d.exists():
                shutil.copytree(src / "data" / f"{split}_seed{s}", d)
                shutil.copy(src / "data" / f"{split}_seed{s}.settings.json", d.parent)
        m = dst / "models" / f"seed{s}"
        if not (m / "base.pt").exists():
            m.mkdir(parents=True, exist_ok=True)
            meta = json.loads((src / "models" / f"seed{s}" / "base.json").read_text())
            settings = _base_settings(cfg, s)
            meta.update(settings=settings, hash=settings_hash(settings), copied_from=str(src))
            (m / "base.json").write_text(json.dumps(meta, indent=1))
            shutil.copy(src / "models" / f"seed{s}" / "base.pt", m / "base.pt")
if not args.analyse:
    for s in seeds:  # one seed per call: every finished seed is on disk and reported at once
        res = run_sweep(cfg.env_id, args.betas, seeds=[s], protocol="refit", out=args.out,
                        config=cfg, workers=1, threads=1, oracle=(s == seeds[0]),
                        progress_bar=False)  # fmt: skip
        for r in res["rows"]:
            print(
                f"seed {s} β {r['beta']:g}: tig {r['time_in_goal']:.3f} return {r['return']:.1f} "
                f"ln det W {r['log_det_W']:.2f} ln λmin W {r['log_min_eig_W']:.2f} "
                f"[refit {r['train_s']:.0f} s, eval {r['eval_s']:.0f} s] "
                f"({time.perf_counter() - t0:.0f} s)",
                flush=True,
            )
    # the whole run's report (results.csv, summary.md with the paired tables): every cell reused
    run_sweep(cfg.env_id, args.betas, seeds=seeds, protocol="refit", out=args.out, config=cfg,
              workers=1, threads=1, oracle=True, progress_bar=False)  # fmt: skip
wanted = set(parse_betas(args.betas)) | {0.0}
rows = [r for r in load_cells(args.out) if r["seed"] in seeds and r["beta"] in wanted]
print("\nsummary (IQMs; Δ cost % is the paper's figure-2 measure, paired):")
print(summary_table(summarize(rows)))
for metric, higher in (("time_in_goal", True), ("return", True), ("mpc_cost", False)):
    summary = paired_summary(rows, metric, higher_is_better=higher)
    print(f"\n{metric}, paired against β = 0 of the same seed:")
    print(paired_table(summary, metric))
    path = os.path.join(args.out, f"paired_{metric}.json")
    with open(path, "w") as f:
        json.dump(summary, f, indent=1)
if args.figure:
    label = f"{args.n_train:,} transitions, {args.criterion}"
    plot_paired({label: paired_summary(rows, "time_in_goal")}, args.figure,
                title="FrameAE swing-up")  # fmt: skip
    print(f"\nfigure: {args.figure}")
if args.train_controllability:
    from pathlib import Path

    from ccmbrl.data import TransitionDataset
    from ccmbrl.evaluation import model_controllability
    from ccmbrl.models import WorldModel

    print("\nln det W / ln λmin W on the training latents vs the held-out ones (mean over seeds):")
    by_beta: dict = {}
    for r in rows:
        folder = Path(args.out)
        ds = TransitionDataset.load(folder / "data" / f"train_seed{r['seed']}")
        m = WorldModel.load(folder / "models" / f"seed{r['seed']}" / f"beta{r['beta']:g}.pt")
        c = model_controllability(m.eval(), ds, seed=r["seed"])
        by_beta.setdefault(r["beta"], []).append(
            (c["log_det_W"], c["log_min_eig_W"], r["log_det_W"], r["log_min_eig_W"])
        )
    for b, v in sorted(by_beta.items()):
        t = [sum(x[i] for x in v) / len(v) for i in range(4)]
        print(f"β {b:g} (n {len(v)}): train ln det W {t[0]:.2f}, ln λmin W {t[1]:.2f}; "
              f"held-out {t[2]:.2f}, {t[3]:.2f}")  # fmt: skip
