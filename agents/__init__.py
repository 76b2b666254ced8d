"""ccmbrl.agents: the MPC agent on Stable-Baselines3's ``BaseAlgorithm`` API."""

from ccmbrl.agents.mpc import MPCAgent
from ccmbrl.agents.policy import MPCPolicy
from ccmbrl.losses import register_plugin

__all__ = ["MPCAgent", "MPCPolicy", "register_plugin"]
