"""ccmbrl.agents: the MPC agent on Stable-Baselines3's ``BaseAlgorithm`` API."""

from ccmbrl.agents.archive import register_plugin
from ccmbrl.agents.mpc import MPCAgent
from ccmbrl.agents.policy import MPCPolicy

__all__ = ["MPCAgent", "MPCPolicy", "register_plugin"]
