"""What :class:`~ccmbrl.agents.MPCAgent` writes to its logger, shows and warns about while it
learns: SB3's off-policy ``time/*`` and ``rollout/*`` records, the ``learn(progress_bar=True)``
bar with the mean episode return and the last refit's loss, and a ``learn`` call too short to
train."""

from __future__ import annotations

import sys
import time
import warnings
from typing import Any

from rich.progress import BarColumn, ProgressColumn, Task, TimeElapsedColumn, TimeRemainingColumn
from rich.text import Text
from stable_baselines3.common.callbacks import ProgressBarCallback
from stable_baselines3.common.utils import safe_mean
from tqdm.rich import FractionColumn, RateColumn
from tqdm.rich import tqdm as rich_tqdm

__all__ = [
    "ReturnProgressBarCallback",
    "dump_logs",
    "last_losses",
    "progress_postfix",
    "warn_if_never_trained",
]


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


def last_losses(history: list[dict[str, float]]) -> dict[str, float]:
    """The last epoch's losses of a refit's history (:func:`ccmbrl.recipes.train_model`).

    :param history: one dict per epoch: the main fit's, then a decoupled model's dynamics
        refit's (keys prefixed ``dynamics/``)
    :return: ``loss`` (the main fit's last ``train/loss``) and, when there was a dynamics
        refit, ``dynamics_loss`` (its last ``dynamics/train/loss``)
    """
    out: dict[str, float] = {}
    for epoch in history:
        if "train/loss" in epoch:
            out["loss"] = float(epoch["train/loss"])
        if "dynamics/train/loss" in epoch:
            out["dynamics_loss"] = float(epoch["dynamics/train/loss"])
    return out


def progress_postfix(agent: Any) -> dict[str, str]:
    """The figures the progress bar shows after the step count.

    :param agent: the agent (its ``ep_info_buffer`` and the losses of its last refit)
    :return: ``ep_rew_mean`` (mean Monitor return of the last ``stats_window_size`` episodes,
        once one has finished), ``loss`` (the last epoch's ``train/loss`` of the last refit)
        and, for a decoupled model, ``dynamics_loss`` (that of its latent-dynamics refit)
    """
    items: dict[str, str] = {}
    if agent.ep_info_buffer:
        items["ep_rew_mean"] = f"{safe_mean([ep['r'] for ep in agent.ep_info_buffer]):.1f}"
    for key, value in (getattr(agent, "_last_fit_losses", None) or {}).items():
        items[key] = f"{value:.4g}"
    return items


class _TextColumn(ProgressColumn):
    """A rich progress column showing a text set from outside (the bar's postfix)."""

    def __init__(self) -> None:
        super().__init__()
        self.text = ""

    def render(self, task: Task) -> Text:
        """:return: the text last set"""
        return Text(self.text, style="progress.data.speed")


class ReturnProgressBarCallback(ProgressBarCallback):
    """SB3's ``ProgressBarCallback`` (tqdm's rich bar over the env steps) whose postfix also
    shows the mean episode return and the last refit's loss (:func:`progress_postfix`), e.g.
    ``ep_rew_mean=-1187.3, loss=412.5, dynamics_loss=0.0213``.

    ``MPCAgent.learn(progress_bar=True)`` uses it in place of SB3's; the figures are refreshed
    when an episode ends or a refit finishes, not at every step.
    """

    def __init__(self) -> None:
        super().__init__()
        self._column = _TextColumn()
        self._seen: tuple[int, int] | None = None

    def _on_training_start(self) -> None:
        # SB3's bar, with tqdm.rich's default columns and one more for the postfix (the rich
        # bar draws its description, not tqdm's postfix)
        self.pbar = rich_tqdm(
            total=self.locals["total_timesteps"] - self.model.num_timesteps,
            progress=(
                "[progress.description]{task.description}"
                "[progress.percentage]{task.percentage:>4.0f}%",
                BarColumn(bar_width=None),
                FractionColumn(),
                "[",
                TimeElapsedColumn(),
                "<",
                TimeRemainingColumn(),
                ",",
                RateColumn(unit="step"),
                "]",
                self._column,
            ),
        )
        self._seen = None
        self.update_postfix()

    def update_postfix(self) -> None:
        """Show the agent's current figures when an episode has ended or a refit finished."""
        seen = (int(self.model._episode_num), int(self.model._n_updates))
        if seen == self._seen:
            return
        self._seen = seen
        self.pbar.set_postfix(progress_postfix(self.model), refresh=False)
        self._column.text = self.pbar.postfix or ""

    def _on_step(self) -> bool:
        self.update_postfix()
        return super()._on_step()
