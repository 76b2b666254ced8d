"""Issue 18, the joint regime: the controllability regulariser acting with FrameAE's encoder from
initialisation (the paper's setting, where the term can shape the latent itself).

The library's sweep cannot do this for FrameAE: ``run_sweep(..., protocol="scratch")`` trains
every β from initialisation with ``train_model(plugins=[ControllabilityLoss(β)])``, but FrameAE's
recipe declares its autoencoder stage ``Stage("model", ..., plugins=False)``, so the plugin acts
only in the ``dynamics`` stage on the frozen codes (``scratch`` for FrameAE is ``refit`` with a
longer autoencoder fit), never on the encoder. This script runs the same recipe through public
library calls (``model.recipe_stages()``, ``ccmbrl.recipes.run_stage``) with two changes to the
autoencoder stage, for every β, β = 0 included:

- ``plugins=True``: ``ControllabilityLoss(beta=β)`` acts there on the latents of the batch in the
  graph (``info["_z"]``), so its gradient reaches the encoder (and the inner dynamics);
- a second plugin, :class:`LatentPrediction`, trains the inner dynamics on the batch's detached
  codes in that stage too (``model.dynamics.loss``; the codes stay detached, so the encoder is
  still shaped only by reconstruction and, now, the regulariser). Without it the inner dynamics
  would see no data during the autoencoder stage and the regulariser would act through an
  untrained network whose only gradient is the regulariser's own (Adam moves it at the full
  learning rate whatever β).

Then the ``dynamics`` stage as the recipe has it (60 epochs on the frozen codes, with the plugin).

One more gap, structural: FrameAE's inner dynamics are a ReLU MLP, whose autograd Jacobians
``A(z) = ∂f/∂z``, ``B(z) = ∂f/∂a`` are piecewise constant in ``z``; ``∂ ln det W / ∂z`` is then
exactly zero and the regulariser cannot reach the encoder at all (measured: encoder gradient 0.0
at initialisation and after training). ``--dynamics-activation silu`` gives the inner dynamics a
smooth activation (every β, β = 0 included, so the pairing stays fair) — the only setting in which
this regime can shape the latent; the run's β = 0 is then a different model from the refit
regime's (ReLU) β = 0.
Each model is scored exactly as a sweep cell (``ccmbrl.sweep.cells.control_scores``: the preset's
planner, protocol, starts), paired against β = 0 of the same seed
(:func:`ccmbrl.report.paired_summary`). The encoder differs per β, so ln det W is not comparable
across β; the scale-invariant ``ln det W − ln det Cov(z)``
(:func:`ccmbrl.control.invariant_log_det_gramian`, on the same held-out latents) is recorded too.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/experiments/regulariser_frameae_joint.py \\
        --n-train 1000 --seeds 10 --betas 0,1e-3 --dynamics-activation silu \\
        --data-from sweeps/frameae_n1000 --out sweeps/frameae_joint_n1000 --figure docs/figures/regulariser_frameae_joint.png

``--data-from`` reuses a refit sweep's datasets (the same per-seed data, so the regimes pair);
without it the data are collected with the sweep's settings. Rerun to resume (finished cells are
kept); ``--analyse`` only re-reads them.
"""

import argparse
import dataclasses
import json
import math
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import torch  # noqa: E402

import ccmbrl  # noqa: E402, F401  (registers the env ids)
from ccmbrl import evaluation as ev  # noqa: E402
from ccmbrl.control import invariant_log_det_gramian, latent_log_det  # noqa: E402
from ccmbrl.data import TransitionDataset, collect  # noqa: E402
from ccmbrl.losses import ControllabilityLoss  # noqa: E402
from ccmbrl.models import model_class  # noqa: E402
from ccmbrl.recipes import run_stage  # noqa: E402
from ccmbrl.report import paired_summary, paired_table, plot_paired  # noqa: E402
from ccmbrl.sweep import make_config, parse_betas  # noqa: E402
from ccmbrl.sweep.cells import control_scores  # noqa: E402


class LatentPrediction:
    """Loss plugin: FrameAE's inner dynamics loss on the batch's detached codes.

    ``z`` (the codes of ``obs``) and the codes of ``next_obs`` are detached, so only the inner
    dynamics / reward model learns from it — as in the recipe's ``dynamics`` stage, but while the
    encoder trains. Its normalisation is the inner model's initial one (``fit_dynamics`` sets it
    from the final codes in the next stage).
    """

    def __call__(self, model, batch, z):
        with torch.no_grad():
            z_next = model.encode(batch["next_obs"]).mean
        lb = {"obs": z.detach(), "next_obs": z_next, "action": batch["action"]}
        for key in ("reward", "terminated"):
            if batch.get(key) is not None:
                lb[key] = batch[key]
        loss, info = model.dynamics.loss(lb)
        return loss, {f"joint/{k[6:] if k.startswith('train/') else k}": v
                      for k, v in info.items() if not k.startswith("_")}  # fmt: skip


def _tag(beta: float) -> str:
    return f"beta{beta:g}"


def dataset(cfg, folder, seed, split, data_from):
    """The seed's dataset: the refit sweep's (``data_from``) or collected like the sweep's."""
    if data_from:
        return TransitionDataset.load(Path(data_from) / "data" / f"{split}_seed{seed}")
    path = Path(folder) / "data" / f"{split}_seed{seed}"
    if path.is_dir():
        return TransitionDataset.load(path)
    env = gym.make(cfg.env_id, **cfg.env_kwargs)
    try:
        n = cfg.n_train if split == "train" else cfg.n_eval_data
        ds = collect(env, n, sampler="uniform", seed=seed if split == "train" else 100_000 + seed)
    finally:
        env.close()
    ds.save(path)
    return ds


def model_kwargs(cfg, activation=None):
    """The preset's model arguments, with the inner dynamics' activation replaced if given."""
    kwargs = dict(cfg.model_kwargs)
    if activation:
        env = gym.make(cfg.env_id, **cfg.env_kwargs)
        default = model_class(cfg.model).for_env(env, **kwargs).dynamics_kwargs  # task's + class's
        env.close()
        kwargs["dynamics_kwargs"] = {**default, "activation": activation}
    return kwargs


def train_joint(cfg, ds, seed, beta, kwargs):
    """FrameAE from initialisation with the plugin in every recipe stage (see the module doc)."""
    torch.manual_seed(seed)  # as the sweep's cells: the same initial weights per seed
    env = gym.make(cfg.env_id, **cfg.env_kwargs)
    model = model_class(cfg.model).for_env(env, **kwargs)
    env.close()
    stages = model.recipe_stages()
    history = {}
    for i, stage in enumerate(stages):
        plugins = [ControllabilityLoss(beta=beta, **cfg.loss_kwargs)]
        if i == 0:  # the autoencoder stage: the plugin on the encoder, the dynamics alongside
            stage = dataclasses.replace(stage, plugins=True)
            plugins = [LatentPrediction(), *plugins]
        h = run_stage(model, stage, ds, plugins=plugins, seed=seed)
        history[stage.name] = h[-1] if h else {}
    return model.eval(), history


def score(cfg, model, held_out, seed):
    """The sweep cell's scores, plus the invariant ln det W on the same held-out latents."""
    env = gym.make(cfg.env_id, **cfg.env_kwargs)
    try:
        control = control_scores(cfg, env, model, seed=seed)
        ctrl = ev.model_controllability(model, held_out, seed=seed)
        # the latents model_controllability measured at (its subsample, seeded the same way)
        idx = torch.randperm(len(held_out), generator=torch.Generator().manual_seed(seed))[:2048]
        obs = torch.as_tensor(held_out.obs[idx])
        with torch.no_grad():
            z = torch.cat([model.encode(obs[i : i + 512]).mean for i in range(0, len(obs), 512)])
        ctrl["log_det_cov_z"] = float(latent_log_det(z))
        ctrl["log_det_W_invariant"] = float(invariant_log_det_gramian(ctrl["log_det_W"], z))
        probe = ev.fit_linear_probe(model, held_out)
        pred = ev.prediction_error(
            model, env, k_max=cfg.k_max, n_trajectories=cfg.n_pred, probe=probe, seed=seed
        )
    finally:
        env.close()
    per_start = {k: [float(x) for x in v] for k, v in control.items() if k.endswith("_per_start")}
    return {
        "mpc_cost": control["mpc_cost"],
        "return": control["return"],
        "time_in_goal": control["time_in_goal"],
        **ctrl,
        **pred,
        **per_start,
    }


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--n-train", type=int, default=1000)
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--betas", default="0,1e-3")
    p.add_argument("--criterion", default="log_det", choices=["log_det", "log_min_eig"])
    p.add_argument("--data-from", help="a refit sweep folder of the same n_train: its datasets")
    p.add_argument("--out", required=True)
    p.add_argument("--analyse", action="store_true", help="only the analysis of finished cells")
    p.add_argument("--figure", help="PNG of the paired time-in-goal differences (plot_paired)")
    p.add_argument(
        "--dynamics-activation",
        choices=["relu", "silu", "tanh", "elu"],
        help="the inner dynamics' activation (default: FrameAE's, ReLU). With ReLU the autograd "
        "Jacobians A(z), B(z) are piecewise constant in z, so the regulariser's gradient to the "
        "encoder is exactly zero: a joint run needs a smooth activation to shape the latent",
    )
    p.add_argument("--quick", action="store_true", help="the preset's tiny budget (a smoke test)")
    args = p.parse_args()

    torch.set_num_threads(1)
    loss_kwargs = {} if args.criterion == "log_det" else {"criterion": args.criterion}
    cfg = make_config(preset="frameae", n_train=args.n_train, loss_kwargs=loss_kwargs,
                      quick=args.quick)  # fmt: skip
    if args.quick:  # the quick preset's epochs for both stages
        import ccmbrl.models.frame_ae as fa

        fa.FrameAE.train_defaults = {**fa.FrameAE.train_defaults, "epochs": 2,
                                     "dynamics_epochs": 2}  # fmt: skip
    kwargs = model_kwargs(cfg, args.dynamics_activation)
    print(f"model kwargs {kwargs}", flush=True)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    betas = sorted(set(parse_betas(args.betas)) | {0.0})
    out = Path(args.out)
    (out / "cells").mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if not args.analyse:
        for s in seeds:
            ds = dataset(cfg, out, s, "train", args.data_from)
            held_out = dataset(cfg, out, s, "eval", args.data_from)
            for b in betas:
                cell = out / "cells" / f"{_tag(b)}_seed{s}.json"
                if cell.exists():
                    continue
                t1 = time.perf_counter()
                model, hist = train_joint(cfg, ds, s, b, kwargs)
                (out / "models" / f"seed{s}").mkdir(parents=True, exist_ok=True)
                model.save(out / "models" / f"seed{s}" / f"{_tag(b)}.pt")
                t2 = time.perf_counter()
                row = {"beta": b, "seed": s, **score(cfg, model, held_out, s),
                       "train_s": round(t2 - t1, 2), "eval_s": round(time.perf_counter() - t2, 2),
                       "last_epoch": hist, "n_train": args.n_train,
                       "criterion": args.criterion, "protocol": "joint",
                       "dynamics_activation": args.dynamics_activation or "relu"}  # fmt: skip
                cell.write_text(json.dumps(row, indent=1))
                print(
                    f"seed {s} β {b:g}: tig {row['time_in_goal']:.3f} return {row['return']:.1f} "
                    f"ln det W {row['log_det_W']:.2f} (invariant "
                    f"{row['log_det_W_invariant']:.2f}, ln det Cov z {row['log_det_cov_z']:.2f}) "
                    f"ln λmin W {row['log_min_eig_W']:.2f} "
                    f"[train {row['train_s']:.0f} s, eval {row['eval_s']:.0f} s] "
                    f"({time.perf_counter() - t0:.0f} s)",
                    flush=True,
                )
    rows = []
    for f in sorted((out / "cells").glob("*.json")):
        r = json.loads(f.read_text())
        if r["seed"] in seeds and r["beta"] in betas:
            rows.append(r)
    for metric, higher in (("time_in_goal", True), ("return", True), ("mpc_cost", False)):
        summary = paired_summary(rows, metric, higher_is_better=higher)
        print(f"\n{metric}, paired against β = 0 of the same seed:")
        print(paired_table(summary, metric))
        (out / f"paired_{metric}.json").write_text(json.dumps(summary, indent=1))
    # per-model figures of a joint run: ln det W is not comparable across β (the encoder differs),
    # the invariant form is; paired_summary's per-model Δ machinery on each
    print("\nper-model figures, mean over seeds, and the paired Δ vs β = 0 [95% CI over seeds]:")
    for key in ("log_det_W_invariant", "log_det_cov_z", "log_det_W", "log_min_eig_W",
                "pred_error_20"):  # fmt: skip
        if not all(key in r and math.isfinite(r[key]) for r in rows):
            continue
        swapped = [{**r, "log_det_W": r[key]} for r in rows]
        for e in paired_summary(swapped, "time_in_goal"):
            d = (f"Δ {e['log_det_W_diff']:+.2f} [{e['log_det_W_diff_lo']:+.2f}, "
                 f"{e['log_det_W_diff_hi']:+.2f}]") if "log_det_W_diff" in e else "reference"  # fmt: skip
            print(f"  {key} β {e['beta']:g} (n {e['n']}): {e['log_det_W']:.3f}  {d}")
    if args.figure:
        label = f"{args.n_train:,} transitions, joint (encoder + dynamics), {args.criterion}"
        plot_paired({label: paired_summary(rows, "time_in_goal")}, args.figure,
                    title="FrameAE swing-up, regulariser from initialisation")  # fmt: skip
        print(f"\nfigure: {args.figure}")
    print(f"\nwall time {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
