"""What :class:`~ccmbrl.agents.MPCAgent` writes to its logger and warns about while it learns:
SB3's off-policy ``time/*`` and ``rollout/*`` records, and a ``learn`` call too short to train."""

from __future__ import annotations

import sys
import time
import warnings
from typing import Any

from stable_baselines3.common.utils import safe_mean


def warn_if_never_trained(total_timesteps: int, learning_starts: int) -> None:
    """Warn (at ``learn``'s caller) when ``learn`` stops before the first fit.

    The loop fits only once ``num_timesteps >= learning_starts``, and stops at the total.

    :param total_timesteps: the step count ``learn`` stops at
    :param learning_starts: the agent's random-action steps before the first fit
    """
    if total_timesteps <= learning_starts:
        warnings.warn(
            f"learn() stops at {total_timesteps} steps, before learning_starts="
            f"{learning_starts}: the world model is never trained in this call (random "
            "actions only, no train/* logs); pass total_timesteps > learning_starts, or a "
            "smaller learning_starts",
            UserWarning,
            stacklevel=3,
        )


def dump_logs(agent: Any) -> None:
    """Write the agent's logger records at ``num_timesteps`` (SB3's off-policy keys).

    :param agent: the agent (its episode count, ``ep_info_buffer``, start time and step counts)
    """
    time_elapsed = max((time.time_ns() - agent.start_time) / 1e9, sys.float_info.epsilon)
    fps = int((agent.num_timesteps - agent._num_timesteps_at_start) / time_elapsed)
    agent.logger.record("time/episodes", agent._episode_num, exclude="tensorboard")
    if agent.ep_info_buffer:
        agent.logger.record(
            "rollout/ep_rew_mean", safe_mean([ep["r"] for ep in agent.ep_info_buffer])
        )
        agent.logger.record(
            "rollout/ep_len_mean", safe_mean([ep["l"] for ep in agent.ep_info_buffer])
        )
    agent.logger.record("time/fps", fps)
    agent.logger.record("time/time_elapsed", int(time_elapsed), exclude="tensorboard")
    agent.logger.record("time/total_timesteps", agent.num_timesteps, exclude="tensorboard")
    agent.logger.dump(step=agent.num_timesteps)
