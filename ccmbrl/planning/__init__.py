"""Model-predictive control in a model's latent space: objectives, planners, one interface.

Split as mbrl-lib splits it: :mod:`~ccmbrl.planning.objectives` (what is minimised),
:mod:`~ccmbrl.planning.base` (the :class:`Planner` interface, the registry),
:mod:`~ccmbrl.planning.sampling` (random shooting, CEM / iCEM, MPPI) and
:mod:`~ccmbrl.planning.ilqr`.
"""

from ccmbrl.oracle import StateOracle, default_horizon, goal_state_for
from ccmbrl.planning.base import (
    PLANNERS,
    LatentDynamics,
    Planner,
    colored_noise,
    make_planner,
    register_planner,
)
from ccmbrl.planning.ilqr import ILQR
from ccmbrl.planning.objectives import Objective, QuadraticCost, RewardObjective
from ccmbrl.planning.sampling import CEM, ICEM, MPPI, RandomShooting

__all__ = [
    "CEM",
    "ICEM",
    "ILQR",
    "MPPI",
    "PLANNERS",
    "LatentDynamics",
    "Objective",
    "Planner",
    "QuadraticCost",
    "RandomShooting",
    "RewardObjective",
    "StateOracle",
    "colored_noise",
    "default_horizon",
    "goal_state_for",
    "make_planner",
    "register_planner",
]
