"""Model-predictive control in a model's latent space, split as mbrl-lib splits it.

- :mod:`~ccmbrl.planning.model_env` — :class:`LatentModelEnv`: the model, the objective, the
  env ↔ model action codec and the one latent rollout;
- :mod:`~ccmbrl.planning.objectives` — what is minimised (:class:`QuadraticCost`,
  :class:`RewardObjective`);
- :mod:`~ccmbrl.planning.base`, :mod:`~ccmbrl.planning.sampling`, :mod:`~ccmbrl.planning.ilqr`
  — the optimisers (:class:`Planner`: random shooting, CEM / iCEM, MPPI, iLQR) over a cost
  function of action sequences, and their registry;
- :mod:`~ccmbrl.planning.mpc` — :class:`MPCController`: model-env + optimiser + goal + warm
  start, on a batch; :mod:`~ccmbrl.planning.horizon` — :func:`resolve_horizon`.
"""

from ccmbrl.oracle import StateOracle, default_horizon, goal_state_for
from ccmbrl.planning.base import (
    PLANNERS,
    Planner,
    colored_noise,
    make_planner,
    register_planner,
)
from ccmbrl.planning.horizon import DEFAULT_HORIZON, resolve_horizon
from ccmbrl.planning.ilqr import ILQR
from ccmbrl.planning.model_env import (
    LatentDynamics,
    LatentModelEnv,
    LocalDynamics,
    ModelActionSpace,
)
from ccmbrl.planning.mpc import OBJECTIVES, MPCController, resolve_objective
from ccmbrl.planning.objectives import Objective, QuadraticCost, RewardObjective
from ccmbrl.planning.sampling import CEM, ICEM, MPPI, RandomShooting
from ccmbrl.planning.value import LatentValue, fit_value, latent_transitions

__all__ = [
    "CEM",
    "DEFAULT_HORIZON",
    "ICEM",
    "ILQR",
    "MPPI",
    "OBJECTIVES",
    "PLANNERS",
    "LatentDynamics",
    "LatentValue",
    "LatentModelEnv",
    "LocalDynamics",
    "MPCController",
    "ModelActionSpace",
    "Objective",
    "Planner",
    "QuadraticCost",
    "RandomShooting",
    "RewardObjective",
    "StateOracle",
    "colored_noise",
    "default_horizon",
    "fit_value",
    "goal_state_for",
    "latent_transitions",
    "make_planner",
    "register_planner",
    "resolve_horizon",
    "resolve_objective",
]
