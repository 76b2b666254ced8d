"""The one MPC controller: model-env + optimiser + goal latent + warm start, on a batch.

:class:`MPCController` is what every model-predictive controller in ccmbrl is: the evaluator's
:class:`~ccmbrl.evaluation.LatentMPC` and the agent's SB3 ``MPCPolicy`` are thin users of it.
Each step it takes a batch of latents (or observations, encoded with the model), lets the
optimiser minimise the model-env's objective over action sequences in one batched call, and
returns the first action of each row in the env's action space (receding horizon).

For a recurrent world model (``model.is_recurrent``, an RSSM) the controller also keeps each
row's belief and the action it last returned: :meth:`MPCController.act` updates the belief with
the new observation and that action (``model.update``) and plans from
``model.belief_latent(belief)``; :meth:`MPCController.reset` restarts the rows' beliefs.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np
import torch

from ccmbrl.planning.model_env import CostFn, LatentModelEnv, LocalDynamics, ModelActionSpace
from ccmbrl.planning.objectives import QuadraticCost, RewardObjective

__all__ = ["OBJECTIVES", "MPCController", "Optimizer", "resolve_objective"]

#: Planning objectives by name (``"auto"``: ``"return"`` for models with a reward head).
OBJECTIVES = ("auto", "return", "quadratic")

GoalLatent = torch.Tensor | Callable[[], torch.Tensor] | None


def _restart_rows(mask: torch.Tensor, fresh: Any, old: Any) -> Any:
    """``old`` with the rows in ``mask`` replaced by ``fresh``'s, through tuples and dicts."""
    if torch.is_tensor(old):
        rows = mask.to(old.device).reshape(-1, *([1] * (old.dim() - 1)))
        return torch.where(rows, fresh.to(old.device), old)
    if isinstance(old, tuple | list):
        return type(old)(_restart_rows(mask, f, o) for f, o in zip(fresh, old, strict=True))
    if isinstance(old, Mapping):
        return {k: _restart_rows(mask, fresh[k], v) for k, v in old.items()}
    raise TypeError(
        f"a belief of type {type(old).__name__} cannot be reset per row: make init_belief and "
        "update return a tensor (first dimension the batch) or a tuple / dict of such tensors"
    )


@runtime_checkable
class Optimizer(Protocol):
    """What the controller needs of a planner (every :class:`~ccmbrl.planning.Planner`)."""

    horizon: int
    needs_dynamics: bool

    def optimize(
        self,
        cost_fn: CostFn,
        actions: ModelActionSpace,
        rows: int = 1,
        *,
        device: Any = None,
        dynamics: LocalDynamics | None = None,
    ) -> torch.Tensor: ...

    def reset(self, mask: Any = None) -> None: ...

    def check_size(self, rows: int = 1, latent_dim: int = 1, action_dim: int = 1) -> None: ...


def resolve_objective(model: Any, objective: Any = "auto") -> Any:
    """An objective name checked against the model (``"auto"`` resolved), or an objective.

    :param model: the world model (its ``has_reward`` decides ``"auto"``)
    :param objective: ``"auto"`` (``"return"`` when the model has a reward head, else
        ``"quadratic"``), ``"return"``, ``"quadratic"``, or an objective callable (returned as is)
    :return: ``"return"``, ``"quadratic"`` or the objective
    """
    if not isinstance(objective, str):
        if not callable(objective):
            raise TypeError(
                f"objective={objective!r} is neither a name nor callable: pass one of "
                f"{OBJECTIVES} or an objective such as QuadraticCost(goal_latent)"
            )
        return objective
    if objective not in OBJECTIVES:
        raise ValueError(
            f"objective={objective!r} is unknown: use one of {OBJECTIVES} or an objective "
            "(e.g. QuadraticCost(goal_latent))"
        )
    has_reward = bool(getattr(model, "has_reward", False))
    if objective == "auto":
        return "return" if has_reward else "quadratic"
    if objective == "return" and not has_reward:
        raise ValueError(
            f"objective='return' needs a reward head, which {type(model).__name__} does not "
            "have: use objective='quadratic' or a model with a reward head"
        )
    return objective


class MPCController:
    """Receding-horizon MPC in a model's latent space, for a batch of envs at once.

    Holds the :class:`~ccmbrl.planning.model_env.LatentModelEnv` (model, objective, action
    codec, rollout), the optimiser (which keeps each row's warm start) and the goal latent.
    ``objective`` is resolved once, here; the quadratic cost is rebuilt only when the goal latent
    changes (a callable ``goal_latent`` that returns a new tensor, e.g. after training).

    :param model: the dynamics (a world model, a ``StateOracle``, any ``LatentDynamics``)
    :param optimizer: a planner (:class:`~ccmbrl.planning.Planner`), e.g. ``make_planner("icem")``
    :param action_space: the env's action space (Box with finite bounds, or Discrete)
    :param objective: ``"auto"``, ``"return"`` (minus the return the model's reward head
        predicts), ``"quadratic"`` (``|z − z_g|²`` around ``goal_latent`` with ``cost_Q`` /
        ``cost_R``) or an objective callable
    :param goal_latent: the goal latent ``(n,)`` or ``(B, n)``, or a function of no arguments
        that gives the current one; needed by ``"quadratic"`` only
    :param cost_Q: latent weight of the quadratic cost (scalar, diagonal or matrix)
    :param cost_R: model-action weight of the quadratic cost
    :param encoder: ``encoder(obs_batch) -> (B, n)`` latents for :meth:`act`; default the
        model's encoder mean (not for a recurrent model, which filters its own belief)
    :param terminal_value: ``V(z)`` added at the end of every plan of the ``"return"``
        objective (a :class:`~ccmbrl.planning.LatentValue`), or ``None``

    A recurrent model (``model.is_recurrent``) is filtered, one belief per row: each
    :meth:`act` sets ``belief = model.update(belief, obs, previous_action)`` (the previous
    action is the model-space action this controller returned for that row, zeros after a
    reset) and plans from ``model.belief_latent(belief)``. :meth:`reset` / :meth:`reset_episodes`
    restart the beliefs of their rows from ``model.init_belief``, as they forget warm starts.
    A stateless model is encoded afresh at every step, exactly as before.
    """

    def __init__(
        self,
        model: Any,
        optimizer: Optimizer,
        action_space: gym.Space,
        *,
        objective: Any = "auto",
        goal_latent: GoalLatent = None,
        cost_Q: Any = 1.0,
        cost_R: Any = 0.01,
        encoder: Callable[[Any], torch.Tensor] | None = None,
        terminal_value: Any = None,
    ) -> None:
        if not callable(getattr(optimizer, "optimize", None)):
            raise TypeError(
                f"optimizer={optimizer!r} has no optimize(cost_fn, actions, ...): pass a "
                "planner, e.g. ccmbrl.planning.make_planner('icem')"
            )
        self.model_env = LatentModelEnv(model, action_space)
        #: whether a belief is filtered per row (the model's ``is_recurrent``)
        self.recurrent = bool(getattr(model, "is_recurrent", False))
        if self.recurrent and encoder is not None:
            raise TypeError(
                f"encoder={encoder!r} was given for the recurrent {type(model).__name__}, which "
                "filters its own belief (model.update): drop encoder="
            )
        self._belief: Any = None  # None: every row restarts at the next act
        self._previous_action: torch.Tensor | None = None
        self._restart: np.ndarray | None = None  # rows restarting at the next act
        self.optimizer = optimizer
        self.cost_Q, self.cost_R = cost_Q, cost_R
        self.encoder = encoder
        resolved = resolve_objective(model, objective)
        #: ``"return"``, ``"quadratic"`` or ``"custom"`` (an objective was passed)
        self.objective_name = resolved if isinstance(resolved, str) else "custom"
        if terminal_value is not None and resolved != "return":
            raise ValueError(
                f"terminal_value is added to the 'return' objective, not to {objective!r}: "
                "use objective='return' (a model with a reward head), or drop terminal_value"
            )
        self._objective = (
            RewardObjective(model, terminal_value=terminal_value) if resolved == "return" else None
        )
        if self.objective_name == "custom":
            self._objective = resolved
        self._goal: GoalLatent = goal_latent
        self._goal_used: torch.Tensor | None = None

    def __repr__(self) -> str:
        return (
            f"MPCController({type(self.model).__name__}, {self.optimizer!r}, "
            f"objective={self.objective_name!r})"
        )

    @property
    def model(self) -> Any:
        """The world model planned with."""
        return self.model_env.model

    @property
    def action_space(self) -> gym.Space:
        """The env's action space (what :meth:`plan` returns actions of)."""
        return self.model_env.action_space

    # -- goal and objective ---------------------------------------------------------------------
    @property
    def goal_latent(self) -> torch.Tensor | None:
        """The current goal latent, or ``None`` when none was given."""
        return self._goal() if callable(self._goal) else self._goal

    def set_goal_latent(self, goal_latent: GoalLatent) -> None:
        """Replace the goal (the quadratic cost follows on the next call).

        :param goal_latent: a latent ``(n,)`` / ``(B, n)`` or a function giving the current one
        """
        self._goal, self._goal_used = goal_latent, None

    @property
    def objective(self) -> Any:
        """What the optimiser minimises through the model-env (``QuadraticCost``,
        ``RewardObjective`` or the objective given)."""
        if self.objective_name != "quadratic":
            return self._objective
        goal = self.goal_latent
        if goal is None:
            raise ValueError(
                "objective='quadratic' needs a goal latent: pass goal_latent=<the encoder mean of "
                "the goal observation>, or use objective='return' with a reward-head model"
            )
        if self._objective is None or goal is not self._goal_used:
            self._objective = QuadraticCost(goal, Q=self.cost_Q, R=self.cost_R)
            self._goal_used = goal
        return self._objective

    # -- acting ---------------------------------------------------------------------------------
    def encode(self, obs: Any) -> torch.Tensor:
        """Latents ``(B, n)`` of a batch of observations (the encoder mean, no gradients).

        For a recurrent model: the belief latent after one update from a fresh belief with a
        zero action (what a row sees at its episode's first step); no row's belief changes.

        :param obs: observations ``(B, *obs_shape)`` as the model's encoder takes them
        :return: latents
        """
        with torch.no_grad():
            if self.encoder is not None:
                return self.encoder(obs)
            if self.recurrent:
                rows = len(obs)
                belief = self.model.update(self.model.init_belief(rows), obs, self._zeros(rows))
                return self.model.belief_latent(belief)
            return self.model.encode(obs).mean

    # -- the belief (recurrent models) ----------------------------------------------------------
    @property
    def belief(self) -> Any:
        """Each row's belief after the last :meth:`act` (``None`` before the first, or after a
        full :meth:`reset`); always ``None`` for a stateless model."""
        return self._belief

    @property
    def previous_action(self) -> torch.Tensor | None:
        """Each row's model-space action ``(B, m)`` that the next belief update is given: the
        one :meth:`act` last returned (zeros for rows reset since); ``None`` when stateless."""
        return self._previous_action

    def _zeros(self, rows: int) -> torch.Tensor:
        return torch.zeros(rows, self.model_env.actions.dim, device=self.model_env.device)

    def filter(self, obs: Any) -> torch.Tensor:
        """Update each row's belief with its new observation; return the latents to plan from.

        The belief of a row that was reset (or of every row, on the first call and whenever the
        batch size changes) restarts from ``model.init_belief`` with a zero previous action.

        :param obs: observations ``(B, *obs_shape)``
        :return: latents ``(B, n)``: ``model.belief_latent`` of the updated beliefs
        """
        if not self.recurrent:
            raise TypeError(
                f"{type(self.model).__name__} is not recurrent (is_recurrent is False): it has no "
                "belief to filter; use encode(obs)"
            )
        model, rows = self.model, len(obs)
        with torch.no_grad():
            prev = self._previous_action
            if self._belief is None or prev is None or len(prev) != rows:
                self._belief, prev = model.init_belief(rows), self._zeros(rows)
            elif self._restart is not None and self._restart.any():
                if len(self._restart) != rows:
                    raise ValueError(
                        f"reset(mask) named {len(self._restart)} rows but act got {rows}: pass "
                        "one mask entry per env of the batch"
                    )
                mask = torch.as_tensor(self._restart)
                self._belief = _restart_rows(mask, model.init_belief(rows), self._belief)
                prev = prev.masked_fill(mask.to(prev.device)[:, None], 0.0)
            self._restart = None
            self._belief = model.update(self._belief, obs, prev)
            self._previous_action = prev
            return model.belief_latent(self._belief)

    def plan(self, z: Any) -> np.ndarray:
        """One MPC step for a batch: optimise from latents ``z``, return each first action.

        :param z: latents ``(B, n)`` (numpy or torch)
        :return: env actions ``(B, *action_space.shape)`` (Discrete: int64 ``(B,)``)
        """
        env = self.model_env
        z = env.check_latents(z)
        self.optimizer.check_size(z.shape[0], env.latent_dim, env.actions.dim)
        env.objective = self.objective
        with torch.no_grad():
            problem = env.at(z)
            dynamics = problem if getattr(self.optimizer, "needs_dynamics", False) else None
            seq = self.optimizer.optimize(
                problem, env.actions, z.shape[0], device=z.device, dynamics=dynamics
            )
        return env.from_model(seq[:, 0])

    def act(self, obs: Any) -> np.ndarray:
        """:meth:`plan` from the latents of a batch of observations (:meth:`encode`; for a
        recurrent model :meth:`filter`, and the returned actions become the rows' previous
        actions).

        :param obs: observations ``(B, *obs_shape)``
        :return: env actions, one per row
        """
        if not self.recurrent:
            return self.plan(self.encode(obs))
        actions = self.plan(self.filter(obs))
        with torch.no_grad():
            self._previous_action = self.model_env.to_model(actions).reshape(len(actions), -1)
        return actions

    def take_over(self, previous_action: Any) -> None:
        """Start every row's belief afresh (``model.init_belief``) at the next :meth:`act`, with
        ``previous_action`` in place of the zeros of an episode's start (warm starts are kept):
        for episodes already under way when the controller takes over (``MPCAgent``'s first
        planned step after its random ones, or whenever its belief was cleared). No effect for
        a stateless model.

        :param previous_action: model-space actions ``(B, m)`` taken before the next
            observations
        """
        if not self.recurrent:
            return
        prev = torch.as_tensor(np.asarray(previous_action), dtype=torch.float32)
        m = self.model_env.actions.dim
        if prev.dim() != 2 or prev.shape[1] != m or not torch.isfinite(prev).all():
            raise ValueError(
                f"previous_action of shape {tuple(prev.shape)} must be finite model-space actions "
                f"(B, {m}), one row per env: pass e.g. to_model_action(space, actions)"
            )
        self._belief = self.model.init_belief(len(prev))
        self._previous_action = prev.to(self.model_env.device)
        self._restart = None

    def reset(self, mask: Any = None) -> None:
        """Forget warm starts: every row (and re-seed the optimiser), or the rows in ``mask``.

        A recurrent model's beliefs (and previous actions) of those rows restart too, from
        ``model.init_belief`` at the next :meth:`act`.

        :param mask: boolean per row, or ``None`` for all
        """
        self.optimizer.reset(mask)
        if not self.recurrent:
            return
        if mask is None:
            self._belief, self._previous_action, self._restart = None, None, None
            return
        rows = np.asarray(mask, dtype=bool).reshape(-1)
        if self._restart is not None and len(self._restart) == len(rows):
            rows = rows | self._restart
        self._restart = rows

    def reset_episodes(self, episode_start: Any) -> None:
        """Forget the warm start of the rows that start an episode; re-seed when all of them do.

        After a full reset an action is a function of the model, the latent and the seed only.

        :param episode_start: a bool per row (or one bool), ``None`` for no reset
        """
        if episode_start is None:
            return
        starts = np.asarray(episode_start, dtype=bool).reshape(-1)
        if starts.size == 0 or not starts.any():
            return
        self.reset(None if starts.all() else starts)
