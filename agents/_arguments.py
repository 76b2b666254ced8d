"""MPCAgent's constructor arguments: which world model its ``policy`` argument names
(:func:`resolve_policy`), the range checks of the others (:func:`check_arguments`) and its loss
plugins (:func:`with_controllability`). Pure functions: each returns a value or raises."""

from __future__ import annotations

import numbers
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.policies import BasePolicy

from ccmbrl.agents.policy import MPCPolicy
from ccmbrl.losses import ControllabilityLoss, check_beta
from ccmbrl.models import MODELS
from ccmbrl.models.base import WorldModel
from ccmbrl.planning.horizon import check_horizon
from ccmbrl.planning.objectives import check_cost_weight
from ccmbrl.planning.value import split_value_kwargs


def resolve_policy(policy: Any) -> tuple[type[BasePolicy], type[WorldModel] | None, Any]:
    """``policy`` argument -> (policy class, world-model class, world-model instance or None)."""
    if isinstance(policy, WorldModel):
        return MPCPolicy, type(policy), policy
    if isinstance(policy, type) and issubclass(policy, WorldModel):
        return MPCPolicy, policy, None
    if isinstance(policy, type) and issubclass(policy, MPCPolicy):
        return policy, None, None  # SB3's load() path: the world model comes from the saved data
    if isinstance(policy, str):
        if policy in ("MPCPolicy", "auto"):
            return MPCPolicy, None, None  # "auto": chosen from the observation space at setup
        by_lower = {name.lower(): cls for name, cls in MODELS.items()}
        if policy.lower() in by_lower:
            return MPCPolicy, by_lower[policy.lower()], None
        raise ValueError(
            f"policy={policy!r} is not a known world model: use one of {sorted(MODELS)}, "
            "a WorldModel subclass, or a WorldModel instance"
        )
    raise TypeError(
        f"policy={policy!r} is not supported: pass a world-model name ({sorted(MODELS)}), "
        "a WorldModel subclass, or a WorldModel instance"
    )


def _is_real(value: Any) -> bool:
    """Whether ``value`` is a real number of any type (``float``, ``np.float32``, …), not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def check_arguments(
    *,
    beta: Any,
    learning_starts: Any,
    train_freq: Any,
    n_epochs: Any,
    batch_size: Any,
    buffer_size: Any,
    horizon: Any,
    goal_state: Any,
    learning_rate: Any = None,
    tensorboard_log: Any = None,
    cost_Q: Any = 1.0,
    cost_R: Any = 0.01,
    refit_growth: Any = 1.0,
    terminal_value: Any = False,
    value_steps: Any = 2_000,
    value_kwargs: Any = None,
) -> None:
    """Refuse ``MPCAgent`` arguments out of range, with the fix in the message.

    ``MPCAgent.load`` builds the agent through the constructor, so a saved agent's arguments
    pass these checks too.

    :param beta: controllability weight (a finite number >= 0)
    :param learning_starts: random-action steps (an integer >= 0)
    :param train_freq: env steps between refits (an integer >= 1)
    :param n_epochs: epochs per refit (an integer >= 1, or ``None``)
    :param batch_size: minibatch size (an integer >= 1, or ``None``)
    :param buffer_size: replay buffer capacity (an integer >= 1)
    :param horizon: planning horizon (a whole number >= 1, or ``None``)
    :param goal_state: true state to steer to (a 1-D finite array, or ``None``)
    :param learning_rate: a finite number > 0, a schedule (a callable of the progress
        remaining), or ``None`` (the model's recipe)
    :param tensorboard_log: log root folder (a ``str`` or ``os.PathLike``), or ``None``
    :param cost_Q: latent weight of the quadratic cost (finite, positive semi-definite)
    :param cost_R: action weight of the quadratic cost (finite, positive semi-definite)
    :param refit_growth: growth of the replay buffer between refits of the recipe's main stage
        (a finite number >= 1.0)
    :param terminal_value: whether to learn and plan with a terminal value (a bool)
    :param value_steps: the value's gradient steps per refit (an integer >= 1)
    :param value_kwargs: the value's options (a dict of the names
        :func:`ccmbrl.planning.value.split_value_kwargs` knows, or ``None``)
    """
    if not isinstance(terminal_value, (bool, np.bool_)):
        raise ValueError(f"terminal_value={terminal_value!r} must be True or False")
    split_value_kwargs(value_kwargs)
    if value_kwargs and not terminal_value:
        raise ValueError(
            f"value_kwargs={value_kwargs!r} configures a terminal value, but terminal_value=False: "
            "pass terminal_value=True as well, or drop value_kwargs"
        )
    check_beta(beta)
    check_cost_weight(cost_Q, "cost_Q")
    check_cost_weight(cost_R, "cost_R")
    if not (
        learning_rate is None
        or callable(learning_rate)
        or (_is_real(learning_rate) and np.isfinite(learning_rate) and learning_rate > 0)
    ):
        raise ValueError(
            f"learning_rate={learning_rate!r} must be a finite number > 0 (e.g. 1e-3), a "
            "schedule (a callable of the progress remaining), or None for the model's recipe"
        )
    if not (_is_real(refit_growth) and np.isfinite(refit_growth) and refit_growth >= 1.0):
        raise ValueError(
            f"refit_growth={refit_growth!r} must be a finite number >= 1.0: the factor by which "
            "the replay buffer grows before the recipe's main stage is refitted again; use 1.0 "
            "(the default) to refit every stage at every refit, or e.g. 1.25"
        )
    if tensorboard_log is not None and not isinstance(tensorboard_log, (str, os.PathLike)):
        raise ValueError(
            f"tensorboard_log={tensorboard_log!r} must be a folder path (a str such as 'runs'), "
            "or None for no TensorBoard log"
        )
    for name, value, low in (
        ("learning_starts", learning_starts, 0),
        ("train_freq", train_freq, 1),
        ("n_epochs", 1 if n_epochs is None else n_epochs, 1),
        ("batch_size", 1 if batch_size is None else batch_size, 1),
        ("buffer_size", buffer_size, 1),
        ("value_steps", value_steps, 1),
    ):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"{name}={value!r} must be an integer >= {low}")
    if horizon is not None:
        check_horizon(horizon)
    if goal_state is not None:
        goal = np.asarray(goal_state)
        if goal.dtype.kind not in "biuf" or goal.ndim != 1 or not np.isfinite(goal).all():
            raise ValueError(
                f"goal_state={goal_state!r} must be a 1-D array of finite numbers shaped like "
                "info['state'] (e.g. [0.0, 0.0] for the pendulum upright at rest)"
            )


def with_controllability(beta: Any, plugins: Sequence[Any] | None) -> list[Any]:
    """The agent's loss plugins: ``plugins`` plus a ``ControllabilityLoss(beta)`` unless they
    have one (then ``beta`` must be 0).

    :param beta: controllability weight
    :param plugins: the user's plugins
    :return: a new list of plugins
    """
    plugins = list(plugins or [])
    has_controllability = any(isinstance(p, ControllabilityLoss) for p in plugins)
    beta = check_beta(beta)
    if has_controllability and beta > 0:
        raise ValueError(
            f"beta={beta} and a ControllabilityLoss in plugins both set the regulariser: "
            "pass one of them"
        )
    if not has_controllability:
        # beta = 0 still logs controllability/* (measured without gradients)
        plugins.append(ControllabilityLoss(beta=beta))
    return plugins
