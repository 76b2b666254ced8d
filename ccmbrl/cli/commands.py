"""The subcommands of ``ccmbrl``, each a thin layer over a library function."""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path
from typing import Any

from ccmbrl.cli.args import (
    CLIError,
    _betas,
    _make_env,
    check_env_id,
    check_out_dir,
    check_out_file,
    check_positive,
    load_model_arg,
    parse_env_kwargs,
    parse_kwargs,
)

DEMO_ENV = "ccmbrl/PixelPendulum-v1"


def _beta_flag(value: float) -> float:
    """``--beta`` through the one β check (:func:`ccmbrl.losses.check_beta`)."""
    from ccmbrl.losses import check_beta

    try:
        return float(check_beta(value))
    except (TypeError, ValueError) as err:
        raise CLIError(f"--beta {value}: {err}") from None


def _check_data_fits(trained_on: Any, data: Any, env_id: str, data_flag: str) -> None:
    """Refuse ``--data`` recorded on another env or time step than ``--env`` gives, naming the
    flag that fixes it (the library's own message names the Python fix)."""
    from ccmbrl._training_inputs import data_spec, spec_mismatch

    found = spec_mismatch(trained_on, data_spec(data))
    if found is None:
        return
    key, what, env_value, data_value = found
    fix = {
        "dt": f"pass --env-kwarg dt={data_value} to train for the data's time step",
        "base_env_id": "pass the --env the data was collected on",
        "action_space": "pass the --env (and --env-kwarg) the data was collected with",
    }[key]
    raise CLIError(
        f"{data_flag} was recorded with {what} {data_value!r} but --env {env_id} has {what} "
        f"{env_value!r}: {fix}"
    )


def _check_model_fits(model: Any, env: Any, env_id: str, model_flag: str) -> None:
    """Refuse scoring a model on an env of another base env or time step than it was trained
    on, naming both and the flag to pass."""
    from ccmbrl._training_inputs import env_spec, spec_mismatch

    found = spec_mismatch(getattr(model, "trained_on", None), env_spec(env))
    if found is None:
        return
    key, what, trained, now = found
    fix = {
        "dt": f"pass --env-kwarg dt={trained} to score it at the time step it was trained for",
        "base_env_id": f"pass an --env of {trained!r}",
        "action_space": "pass the --env (and --env-kwarg) it was trained with",
    }[key]
    raise CLIError(
        f"{model_flag} was trained on {what} {trained!r} but --env {env_id} has {what} "
        f"{now!r}: {fix}"
    )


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
    """``ccmbrl demo``: the main job — the pendulum swung up from pixels, beside the oracle and a
    state model, β = 0 and β > 0 (:func:`ccmbrl.demo.run_demo`)."""
    from ccmbrl.demo import DemoConfig, run_demo

    out = check_out_dir(args.out)
    env_id = check_env_id(args.env)
    cfg = DemoConfig.quick(env_id) if args.quick else DemoConfig.for_env(env_id)
    if args.seed is not None:
        cfg.seed = args.seed
    if args.beta is not None:
        cfg.beta = _beta_flag(args.beta)
    run_demo(out, cfg, progress_bar=not args.quiet, verbose=not args.quiet, threads=args.threads)
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    """``ccmbrl run SPEC.json``: one experiment spec (:class:`ccmbrl.experiment.ExperimentSpec`)
    run by :func:`ccmbrl.experiment.run`; its result JSON is written atomically."""
    from ccmbrl.experiment import ExperimentSpec, run

    spec_path = Path(args.spec)
    if not spec_path.is_file():
        raise CLIError(f"no spec file at {args.spec!r}: write one with ExperimentSpec(...).save()")
    spec = ExperimentSpec.load(spec_path)
    out = check_out_file(args.out or spec_path.with_name(spec_path.stem + ".result.json"))
    result = run(spec, progress_bar=not args.quiet)
    path = result.save(out)
    for row in result.rows:
        scores = {k: round(row[k], 4) for k in ("time_in_goal", "return") if k in row}
        print(f"seed {row['seed']}: {json.dumps(scores)}; {row['ms_per_action']:.1f} ms/action, "
              f"train {row['train_s']:.0f} s")  # fmt: skip
    print(f"result written to {path}")
    return 0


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
    """``ccmbrl train``: fit a world model with its recipe and the controllability regulariser."""
    import torch

    from ccmbrl.data import TransitionDataset, collect
    from ccmbrl.losses import ControllabilityLoss
    from ccmbrl.models import default_model_name, model_class
    from ccmbrl.recipes import train_model

    env_id = check_env_id(args.env)
    out = check_out_file(args.out)
    beta = _beta_flag(args.beta)
    check_positive(args, "epochs", "batch_size", "n")
    if args.lr is not None and not (args.lr > 0 and math.isfinite(args.lr)):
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
    name = args.model or default_model_name(env.observation_space)  # the agent's default too
    model = model_class(name).for_env(env)
    env.close()
    if args.data:
        _check_data_fits(model.trained_on, ds, env_id, f"--data {args.data!r}")
    # β = 0 keeps the plugin too (measured without gradients): every run logs controllability/*
    plugins = [ControllabilityLoss(beta=beta, criterion=args.criterion)]
    history = train_model(
        model,
        ds,
        plugins=plugins,
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        tensorboard_log=args.tensorboard_log,
        tb_log_name=f"{name}_beta{beta:g}",
        init_from=init_from,
        checkpoint=ckpt,
        resume=resume,
        progress_bar=not args.quiet,
    )
    if len(model.recipe_stages()) > 1:  # later stages ran after the first one's checkpoints
        model.save(ckpt)
    last = {k: round(v, 4) for k, v in history[-1].items() if isinstance(v, float)}
    print(f"model written to {ckpt}; last epoch: {json.dumps(last)}")
    return 0


def eval_config(args: argparse.Namespace, env_id: str) -> Any:
    """The sweep config ``ccmbrl evaluate`` scores with: the env's preset, with the flags given.

    The preset's planner settings apply to the preset's planner only, and its start count to its
    own protocol (another ``--protocol`` brings its own).

    :param args: parsed ``evaluate`` arguments
    :param env_id: the env id
    :return: a :class:`ccmbrl.sweep.SweepConfig`
    """
    from ccmbrl import evaluation as ev
    from ccmbrl.sweep import make_config

    preset = make_config(env_id)
    protocol = ev.get_protocol(args.protocol or preset.eval_protocol)
    planner = args.planner or preset.planner
    planner_kwargs = dict(preset.planner_kwargs) if planner == preset.planner else {}
    if args.horizon is not None:
        planner_kwargs["horizon"] = args.horizon
    same = protocol.name == preset.eval_protocol
    return make_config(
        env_id,
        env_kwargs=parse_env_kwargs(args.env_kwarg, env_id),
        eval_protocol=protocol.name,
        planner=planner,
        planner_kwargs=planner_kwargs,
        n_starts=args.starts or (None if same else protocol.n_starts),
        eval_steps=args.steps,
        state_R=args.state_r,
    )


def cmd_evaluate(args: argparse.Namespace) -> int:
    """``ccmbrl evaluate``: MPC cost, return, time-in-goal (and controllability) of a model, scored
    as the sweep scores it (:func:`ccmbrl.sweep.control_scores`)."""
    from ccmbrl import evaluation as ev
    from ccmbrl.planning import resolve_horizon
    from ccmbrl.sweep import control_scores

    env_id = check_env_id(args.env)
    check_positive(args, "horizon", "steps", "starts")
    env = _make_env(env_id, args.env_kwarg)
    cfg = eval_config(args, env_id)
    model = None if args.model == "oracle" else load_model_arg(args.model, "--model")
    if model is not None:
        _check_model_fits(model, env, env_id, f"--model {args.model!r}")
    res = control_scores(cfg, env, model, seed=args.seed, progress_bar=not args.quiet)
    report = {k: v for k, v in res.items() if not k.endswith("_per_start")}
    if args.data and model is not None:
        from ccmbrl.data import TransitionDataset

        report.update(ev.model_controllability(model, TransitionDataset.load(args.data)))
    horizon = cfg.planner_kwargs.get("horizon", ev.get_protocol(cfg.eval_protocol).horizon)
    horizon = resolve_horizon(env, horizon)  # the protocol's horizon is the explicit override
    report = {"protocol": cfg.eval_protocol, "planner": cfg.planner, "horizon": horizon, **report}
    print(json.dumps(report, indent=1))
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    """``ccmbrl sweep``: the β sweep, resumable, with its report."""
    from ccmbrl.sweep import DEFAULT_GRID, PRESET_PROTOCOLS, QUICK_GRID, make_config

    preset = getattr(args, "preset", None)
    if args.env is None:
        args.env = DEMO_ENV if preset is None else make_config(preset=preset).env_id
    env_id = check_env_id(args.env)
    if args.protocol is None:
        args.protocol = PRESET_PROTOCOLS.get(preset, "finetune")
    grid = QUICK_GRID if args.quick else DEFAULT_GRID
    betas = grid["betas"] if args.betas is None else _betas(args.betas)
    args.seeds = grid["seeds"] if args.seeds is None else args.seeds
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
    try:
        base = make_config(env_id, preset=preset)
        # on top of the preset's model and loss arguments, not instead of them
        if args.model_kwarg:
            given = parse_kwargs(args.model_kwarg, "--model-kwarg architecture=generic")
            overrides["model_kwargs"] = {**base.model_kwargs, **given}
        if args.loss_kwarg:
            given = parse_kwargs(args.loss_kwarg, "--loss-kwarg criterion=log_min_eig")
            overrides["loss_kwargs"] = {**base.loss_kwargs, **given}
        cfg = make_config(env_id, quick=args.quick, preset=preset, **overrides)
    except ValueError as err:
        raise CLIError(str(err)) from None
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
    """``ccmbrl compare``: MPC agent vs SB3 model-free agents (:func:`ccmbrl.compare.compare`);
    writes ``compare.json``, the TensorBoard runs and ``curves.png`` (return against env steps and
    against wall time)."""
    from ccmbrl.compare import compare, parse_algo_timesteps, plot_eval_curves, plot_runs

    env_id = check_env_id(args.env)
    out = check_out_dir(args.out)
    algos = [a.strip() for a in args.algos.split(",") if a.strip()] if args.algos else None
    try:
        algo_timesteps = parse_algo_timesteps(args.algo_timesteps or ())
    except ValueError as err:
        raise CLIError(f"--algo-timesteps {err}") from None
    # only what the user passed: compare() makes the env with its own defaults otherwise
    env_kwargs = parse_env_kwargs(args.env_kwarg, env_id) if args.env_kwarg else None
    mpc_kwargs = (
        parse_kwargs(args.mpc_kwarg, "--mpc-kwarg refit_growth=1.5") if args.mpc_kwarg else None
    )
    try:
        result = compare(
            env_id,
            args.timesteps,
            algos=algos,
            algo_timesteps=algo_timesteps or None,
            tensorboard_log=str(out / "runs"),
            seed=args.seed,
            n_eval_episodes=args.episodes,
            eval_freq=args.eval_freq,
            mpc_kwargs=mpc_kwargs,
            env_kwargs=env_kwargs,
            progress_bar=not args.quiet,
            print_table=True,
        )
    except ValueError as err:
        raise CLIError(str(err)) from None
    result.save(out / "compare.json")
    runs = [os.path.basename(r["run_dir"].rstrip("/")) for r in result.rows]
    plot_runs(out / "runs", out / "curves.png", runs=runs, x=("steps", "seconds"),
              title=f"{env_id}: rollout/ep_rew_mean")  # fmt: skip
    written = [out / "compare.json", out / "curves.png"]
    if args.eval_freq is not None:
        plot_eval_curves([result], out / "eval_curves.png")
        written.append(out / "eval_curves.png")
    print(
        f"\nwritten: {', '.join(map(str, written))}; "
        f"TensorBoard: tensorboard --logdir {out / 'runs'}"
    )
    return 0
