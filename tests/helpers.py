"""Small builders the test modules share."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from ccmbrl.data import TransitionDataset

#: The action space of the tiny datasets: the pendulum's torque.
BOX = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)


def tiny_agent_zip(path: Path, **kwargs: Any) -> Path:
    """Save a tiny E2C pixel-pendulum agent (16-step episodes, a 2-step CEM) to ``path``.

    :param path: the zip to write
    :param kwargs: further ``MPCAgent`` arguments (e.g. ``beta=0.5``)
    :return: ``path``
    """
    from ccmbrl.agents import MPCAgent

    agent = MPCAgent(
        "E2C",
        gym.make("ccmbrl/PixelPendulum-v1", max_episode_steps=16),
        planner="cem",
        horizon=2,
        planner_kwargs=dict(num_samples=8, num_elites=2, iterations=1),
        seed=0,
        device="cpu",
        **kwargs,
    )
    agent.save(path)
    return path


def format2_agent_zip(src: Path, dst: Path) -> Path:
    """Rewrite an agent zip into format 2 (``ccmbrl.MPCAgent/2``), the layout ccmbrl wrote before
    the world model got its own member: ``data`` names the world model's class and config, and
    ``policy.pth`` holds its weights (prefix ``world_model.``) beside the rest of the policy.

    :param src: a zip written by ``MPCAgent.save``
    :param dst: the zip to write
    :return: ``dst``
    """
    with zipfile.ZipFile(src) as zin:
        members = {info.filename: zin.read(info.filename) for info in zin.infolist()}
    model = torch.load(io.BytesIO(members.pop("world_model.pt")), weights_only=True)
    policy = torch.load(io.BytesIO(members["policy.pth"]), weights_only=True)
    data = json.loads(members["data"])
    data["ccmbrl_format"] = "ccmbrl.MPCAgent/2"
    data["world_model_class"] = {
        ":type:": "<class 'type'>",
        ":ccmbrl:": {"kind": "world_model_class", "name": model["class"]},
    }
    data["world_model_config"] = json.loads(model["config"])
    if isinstance(data.get("plugins"), dict):  # format 2 wrote each config beside its type
        form = data["plugins"][":ccmbrl:"]
        form["plugins"] = [{"type": p["type"], **p["config"]} for p in form["plugins"]]
    members["data"] = json.dumps(data, indent=4).encode()
    weights = {f"world_model.{k}": v for k, v in model["state_dict"].items()}
    buf = io.BytesIO()  # in the policy's state-dict order: its own buffer, the model, the cost
    torch.save({"goal_obs": policy.pop("goal_obs"), **weights, **policy}, buf)
    members["policy.pth"] = buf.getvalue()
    with zipfile.ZipFile(dst, "w", compression=zipfile.ZIP_STORED) as zout:
        for name, content in members.items():
            zout.writestr(name, content)
    return dst


def tiny_dataset(
    n: int = 16,
    *,
    shape: tuple[int, ...] = (2, 16, 16),
    action_space: gym.Space = BOX,
    seed: int = 0,
    reward: bool = False,
    **kwargs: Any,
) -> TransitionDataset:
    """A seeded dataset of random frames (``next_obs`` is ``obs`` rolled by one).

    :param n: transitions
    :param shape: observation shape ``(frames, H, W)``
    :param action_space: a Box of one dimension or a Discrete space
    :param seed: seed of the frames, actions and rewards (drawn in that order)
    :param reward: also draw a reward per transition
    :param kwargs: further ``TransitionDataset.from_tensors`` arguments (``env_id``, ``meta``)
    :return: the dataset
    """
    g = torch.Generator().manual_seed(seed)
    obs = torch.randint(0, 256, (n, *shape), dtype=torch.uint8, generator=g)
    if isinstance(action_space, gym.spaces.Discrete):
        action = torch.randint(0, action_space.n, (n,), generator=g)
    else:
        action = torch.rand(n, 1, generator=g) * 4 - 2
    if reward:
        kwargs["reward"] = torch.rand(n, generator=g)
    return TransitionDataset.from_tensors(
        obs=obs,
        action=action,
        next_obs=obs.roll(1, 0),
        observation_space=gym.spaces.Box(0, 255, shape, np.uint8),
        action_space=action_space,
        **kwargs,
    )
