"""Figures: the paper's prediction strip (figures 3–4), and an atomic ``save_figure``."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from ccmbrl._atomic import atomic_path
from ccmbrl.envs import base_env_id
from ccmbrl.evaluation.diagnostics import open_loop_latents, rollout_actions, true_trajectory
from ccmbrl.models.base import WorldModel
from ccmbrl.tasks import get_task

__all__ = ["prediction_strip", "save_figure"]


def prediction_strip(
    env: gym.Env,
    models: Mapping[str, WorldModel],
    path: str | os.PathLike,
    *,
    start_state: np.ndarray | None = None,
    rows: Sequence[int] = (0, 2, 7, 8, 9),
    actions: str = "zero",
    title: str | None = None,
) -> Path:
    """Write the paper's prediction strip (figures 3–4) as a PNG grid.

    Column "true" is the env's own trajectory; each further column a model's open-loop prediction
    (decoded, current frame) from the same first observation and actions. Rows are the time steps
    ``rows``. Default start: the task's ``strip_start`` (:mod:`ccmbrl.tasks`).

    :param env: the pixel env
    :param models: column label → model, e.g. ``{"β = 0.5": m1, "β = 0": m0}``
    :param path: PNG file to write (atomically)
    :param start_state: true start state (default: the task's ``strip_start``)
    :param rows: time steps shown
    :param actions: ``"zero"`` (passive dynamics) or ``"random"``
    :param title: figure title
    :return: the path written
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base = base_env_id(env)
    if start_state is None:
        strip_start = get_task(base).strip_start
        if strip_start is None:
            raise ValueError(f"no default strip start for {base}: pass start_state=")
        start_state = np.asarray(strip_start)
    k = max(rows)
    acts = rollout_actions(env, k, seed=0, kind=actions)
    obs, _ = true_trajectory(env, start_state, acts, ignore_termination=True)
    if len(obs) <= k:
        raise ValueError(
            f"the env ended after {len(obs) - 1} steps, before row t{k}: pick earlier rows "
            "or a start state that does not terminate"
        )
    undecodable = [label for label, model in models.items() if not model.has_decoder]
    if undecodable:
        raise ValueError(
            f"models {undecodable} have no decoder (has_decoder is False), so their predictions "
            "cannot be drawn as images: leave them out of the strip"
        )
    columns = {"true": obs[:, -1].astype(np.float64) / 255.0}
    for label, model in models.items():
        zs = open_loop_latents(model, obs[0], acts, env.action_space)
        with torch.no_grad():
            columns[label] = model.decode(zs)[:, -1].cpu().numpy()
    fig, axes = plt.subplots(
        len(rows), len(columns), figsize=(1.6 * len(columns), 1.6 * len(rows)), squeeze=False
    )
    # observations are dark objects on white: reversed maps keep the background white
    cmaps = ["gray", "Reds_r", "Blues_r", "Greens_r", "Purples_r"]
    for c, (label, frames) in enumerate(columns.items()):
        for r, t in enumerate(rows):
            ax = axes[r][c]
            ax.imshow(frames[t], cmap=cmaps[c % len(cmaps)], vmin=0, vmax=1)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(label, fontsize=9)
            if c == 0:
                ax.set_ylabel(f"t{t}", fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def save_figure(fig: Any, path: str | os.PathLike, dpi: int = 120) -> Path:
    """Save a matplotlib figure atomically (temporary file, then rename) and close it.

    :param fig: the figure
    :param path: destination (PNG)
    :param dpi: resolution
    :return: the path written
    """
    import matplotlib.pyplot as plt

    path = Path(path)
    try:
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=dpi)
    finally:
        plt.close(fig)
    return path
