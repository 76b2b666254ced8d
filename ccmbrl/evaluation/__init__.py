"""Evaluation of world models and controllers: one closed-loop evaluator, diagnostics, figures.

Split by job:

- :mod:`~ccmbrl.evaluation.protocols` — start states, goal regions, the original-space cost;
- :mod:`~ccmbrl.evaluation.control` — the one closed-loop evaluator (:func:`evaluate_controller`;
  :func:`evaluate_control` for a model and a planner);
- :mod:`~ccmbrl.evaluation.controllers` — the :class:`Controller` protocol and what plugs into
  it: latent MPC, the oracle, an SB3 policy, zero and random baselines;
- :mod:`~ccmbrl.evaluation.diagnostics` — controllability, linear probe, k-step prediction errors;
- :mod:`~ccmbrl.evaluation.probes` — held-out latent probes (R² per state component) and k-step
  open-loop latent / reward errors on the env, also as a ``fit`` callback for TensorBoard, and
  on a dataset's own trajectories (:func:`open_loop_errors`);
- :mod:`~ccmbrl.evaluation.figures` — the prediction strip, ``save_figure``.

Every name is importable from ``ccmbrl.evaluation`` itself.
"""

from ccmbrl.evaluation.control import (
    Rollout,
    episode_returns,
    evaluate_control,
    evaluate_controller,
    run_episode,
    run_mpc,
)
from ccmbrl.evaluation.controllers import (
    Controller,
    LatentMPC,
    PolicyController,
    RandomController,
    StateNoiseController,
    ValueController,
    ZeroController,
    encoder_latent_fn,
    goal_latent,
    mpc_controller,
    oracle_controller,
    oracle_cost,
    oracle_latent_fn,
    zero_action,
)
from ccmbrl.evaluation.controllers import LatentFn as LatentFn
from ccmbrl.evaluation.diagnostics import (
    LinearProbe,
    encode_means,
    fit_linear_probe,
    model_controllability,
    open_loop_latents,
    prediction_error,
    rollout_actions,
    state_features,
    true_trajectory,
)
from ccmbrl.evaluation.figures import prediction_strip, save_figure
from ccmbrl.evaluation.probes import (
    ProbeCallback,
    kstep_errors,
    open_loop_errors,
    probe_features,
    probe_r2,
)
from ccmbrl.evaluation.protocols import (
    PROTOCOLS,
    Protocol,
    action_vector,
    check_protocol,
    default_protocol,
    get_protocol,
    quadratic_state_cost,
    wrap_angle,
)

__all__ = [
    "ProbeCallback",
    "encode_means",
    "kstep_errors",
    "probe_features",
    "probe_r2",
    "PROTOCOLS",
    "Controller",
    "LatentMPC",
    "LinearProbe",
    "PolicyController",
    "Protocol",
    "RandomController",
    "StateNoiseController",
    "ValueController",
    "Rollout",
    "ZeroController",
    "action_vector",
    "check_protocol",
    "default_protocol",
    "encoder_latent_fn",
    "episode_returns",
    "evaluate_control",
    "evaluate_controller",
    "fit_linear_probe",
    "get_protocol",
    "goal_latent",
    "model_controllability",
    "mpc_controller",
    "open_loop_errors",
    "open_loop_latents",
    "oracle_controller",
    "oracle_cost",
    "oracle_latent_fn",
    "prediction_error",
    "prediction_strip",
    "quadratic_state_cost",
    "rollout_actions",
    "run_episode",
    "run_mpc",
    "save_figure",
    "state_features",
    "true_trajectory",
    "wrap_angle",
    "zero_action",
]
