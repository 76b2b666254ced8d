"""``MPCAgent(refit_growth=...)``: the recipe's main stage (FrameAE's autoencoder) is refitted on
a geometric schedule of the replay buffer's size, its later stages (the latent dynamics) at every
refit; the schedule survives ``save`` / ``load`` and a resumed ``learn``.

The stage runner ``ccmbrl.recipes.run_stage`` is spied on (and, where the fits themselves do not
matter, stubbed), so the tests see which stage ran on how many transitions. Budgets are tiny.
"""

from __future__ import annotations

import json
import math
import zipfile
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from helpers import tiny_dataset

import ccmbrl  # noqa: F401  (registers the ccmbrl/ ids)
from ccmbrl import recipes
from ccmbrl.agents import MPCAgent
from ccmbrl.models import MLP, FrameAE

PENDULUM = "ccmbrl/PixelPendulum-v1"
EPISODE = 20


def _pixel_agent(**kwargs: Any) -> MPCAgent:
    """The default pixel agent (FrameAE): a refit every 10 steps from step 10, tiny budgets."""
    settings: dict[str, Any] = dict(
        learning_starts=10,
        train_freq=10,
        n_epochs=1,
        horizon=2,
        policy_kwargs=dict(hidden=16, dynamics_kwargs={"hidden": 16}),
        planner="cem",
        planner_kwargs=dict(num_samples=8, num_elites=2, iterations=1),
        seed=0,
        device="cpu",
    )
    settings.update(kwargs)
    return MPCAgent(env=gym.make(PENDULUM, max_episode_steps=EPISODE), **settings)


def _spy(monkeypatch: pytest.MonkeyPatch, *, fit: bool) -> list[tuple[str, int]]:
    """Record ``(stage name, transitions)`` of every stage run; ``fit=False`` stubs the fit."""
    calls: list[tuple[str, int]] = []
    real = recipes.run_stage

    def run_stage(model, stage, dataset, **kwargs):
        calls.append((stage.name, len(dataset)))
        if fit:
            return real(model, stage, dataset, **kwargs)
        return [{"train/loss": float(len(calls))}]

    monkeypatch.setattr(recipes, "run_stage", run_stage)
    return calls


def _logged(monkeypatch: pytest.MonkeyPatch, agent: MPCAgent) -> list[tuple[int, int]]:
    """Record ``(num_timesteps, train/main_stage_refit)`` after every ``train()``."""
    logged: list[tuple[int, int]] = []
    train = agent.train

    def recording_train() -> None:
        train()
        logged.append((agent.num_timesteps, agent.logger.name_to_value["train/main_stage_refit"]))

    monkeypatch.setattr(agent, "train", recording_train)
    return logged


def _sizes(calls: list[tuple[str, int]], name: str) -> list[int]:
    return [n for stage, n in calls if stage == name]


# -- the schedule ------------------------------------------------------------------------------
def test_growth_two_refits_the_autoencoder_at_doubled_buffers_and_dynamics_every_time(
    monkeypatch,
) -> None:
    agent = _pixel_agent(refit_growth=2.0)
    assert isinstance(agent.world_model, FrameAE)
    calls = _spy(monkeypatch, fit=True)  # real fits: the dynamics refit on the frozen encoder
    logged = _logged(monkeypatch, agent)
    agent.learn(80)

    refits = list(range(10, 80, 10))  # the buffer holds num_timesteps transitions
    assert _sizes(calls, "dynamics") == refits  # every refit
    assert _sizes(calls, "model") == [10, 20, 40]  # the first fit, then each doubling
    assert [n for n, _ in logged] == refits
    assert [main for _, main in logged] == [1, 1, 0, 1, 0, 0, 0]
    assert agent._n_updates == len(refits) and agent._last_fit_timestep == 70
    assert (agent._last_main_fit_size, agent._stored_since_main_fit) == (40, 40)
    assert agent.main_stage_due()  # 80 transitions now: a refit at step 80 would fit it
    # the progress bar keeps the last autoencoder loss beside the latest dynamics loss
    assert set(agent._last_fit_losses) == {"loss", "dynamics_loss"}


def test_growth_one_fits_every_stage_at_every_refit(monkeypatch) -> None:
    agent = _pixel_agent()  # refit_growth=1.0, the default
    assert agent.refit_growth == 1.0
    calls = _spy(monkeypatch, fit=False)
    logged = _logged(monkeypatch, agent)
    agent.learn(50)

    refits = [10, 20, 30, 40]
    assert _sizes(calls, "model") == _sizes(calls, "dynamics") == refits
    assert [name for name, _ in calls] == ["model", "dynamics"] * len(refits)  # in order
    assert [main for _, main in logged] == [1] * len(refits)
    assert agent._n_updates == len(refits)


def test_full_buffer_still_refits_the_main_stage(monkeypatch) -> None:
    """A full buffer no longer grows: the transitions that replace old ones count."""
    agent = _pixel_agent(refit_growth=1.5, buffer_size=20)
    calls = _spy(monkeypatch, fit=False)
    agent.learn(80)
    # refits at 10..70; the buffer holds min(t, 20): main at 10, 20 (>= 15), then every 10 taken
    # in (0.5 × 20): 30, 40, 50, 60, 70
    assert _sizes(calls, "dynamics") == [10, 20, 20, 20, 20, 20, 20]
    assert len(_sizes(calls, "model")) == 7
    agent = _pixel_agent(refit_growth=2.0, buffer_size=20)
    calls = _spy(monkeypatch, fit=False)
    agent.learn(80)
    # main at 10, 20 (doubled), then after 20 more taken in: 40, 60
    assert _sizes(calls, "model") == [10, 20, 20, 20]
    assert agent._last_main_fit_size == 20 and agent._stored_since_main_fit == 20


def test_one_stage_model_skips_the_refits_whose_main_stage_is_not_due(monkeypatch) -> None:
    agent = MPCAgent(
        "MLP",
        gym.make("Pendulum-v1", max_episode_steps=EPISODE),
        learning_starts=10,
        train_freq=10,
        refit_growth=2.0,
        horizon=2,
        planner="cem",
        planner_kwargs=dict(num_samples=8, num_elites=2, iterations=1),
        policy_kwargs=dict(hidden=16),
        seed=0,
        device="cpu",
    )
    calls = _spy(monkeypatch, fit=False)
    logged = _logged(monkeypatch, agent)
    agent.learn(80)
    assert calls == [("model", 10), ("model", 20), ("model", 40)]
    # the refits still come every train_freq steps; those with nothing due fit nothing and are
    # not counted as updates
    assert logged == [(10, 1), (20, 1), (30, 0), (40, 1), (50, 0), (60, 0), (70, 0)]
    assert agent._n_updates == 3 and agent._last_fit_timestep == 70


# -- save / load ---------------------------------------------------------------------------------
def _rewrite_data(src: Path, dst: Path, drop: set[str]) -> Path:
    """``src`` with the ``data`` entries ``drop`` removed (a zip written before them)."""
    with zipfile.ZipFile(src) as zin:
        members = {info.filename: zin.read(info.filename) for info in zin.infolist()}
    data = json.loads(members["data"])
    for key in drop:
        data.pop(key)
    members["data"] = json.dumps(data, indent=4).encode()
    with zipfile.ZipFile(dst, "w", compression=zipfile.ZIP_STORED) as zout:
        for name, content in members.items():
            zout.writestr(name, content)
    return dst


def test_save_load_keeps_the_schedule_and_a_resumed_learn_continues_it(
    monkeypatch, tmp_path
) -> None:
    calls = _spy(monkeypatch, fit=False)
    agent = _pixel_agent(refit_growth=2.0)
    agent.learn(50)  # refits at 10, 20, 30, 40; main at 10, 20, 40
    assert _sizes(calls, "model") == [10, 20, 40]
    state = (agent._last_main_fit_size, agent._stored_since_main_fit)
    assert state == (40, 10)
    agent.save(tmp_path / "agent.zip")
    agent.save_replay_buffer(tmp_path / "buffer")
    data = json.loads(zipfile.ZipFile(tmp_path / "agent.zip").read("data"))
    assert (data["refit_growth"], data["_last_main_fit_size"]) == (2.0, 40)

    env = gym.make(PENDULUM, max_episode_steps=EPISODE)
    loaded = MPCAgent.load(tmp_path / "agent.zip", env=env, device="cpu")
    assert loaded.refit_growth == 2.0
    assert (loaded._last_main_fit_size, loaded._stored_since_main_fit) == state
    loaded.load_replay_buffer(tmp_path / "buffer")
    calls.clear()
    loaded.learn(40, reset_num_timesteps=False)  # on to 90: refits at 50, 60, 70, 80
    assert _sizes(calls, "dynamics") == [50, 60, 70, 80]
    assert _sizes(calls, "model") == [80]  # as an uninterrupted run: 10, 20, 40, 80

    calls.clear()
    _pixel_agent(refit_growth=2.0).learn(90)
    assert _sizes(calls, "model") == [10, 20, 40, 80]


def test_a_zip_from_before_refit_growth_refits_every_stage(monkeypatch, tmp_path) -> None:
    calls = _spy(monkeypatch, fit=False)
    agent = _pixel_agent(refit_growth=2.0)
    agent.learn(30)
    agent.save(tmp_path / "agent.zip")
    agent.save_replay_buffer(tmp_path / "buffer")
    old = _rewrite_data(
        tmp_path / "agent.zip",
        tmp_path / "old.zip",
        {"refit_growth", "_last_main_fit_size", "_stored_since_main_fit"},
    )
    env = gym.make(PENDULUM, max_episode_steps=EPISODE)
    loaded = MPCAgent.load(old, env=env, device="cpu")
    assert loaded.refit_growth == 1.0 and loaded._last_main_fit_size is None
    assert loaded._n_updates == 2 and loaded.main_stage_due()
    loaded.load_replay_buffer(tmp_path / "buffer")
    calls.clear()
    loaded.learn(20, reset_num_timesteps=False)  # refits at 30, 40: every stage, as before
    assert _sizes(calls, "model") == _sizes(calls, "dynamics") == [30, 40]

    # the same old zip with a schedule asked for at load: its first refit fits every stage
    growing = MPCAgent.load(old, env=env, device="cpu", refit_growth=2.0)
    growing.load_replay_buffer(tmp_path / "buffer")
    calls.clear()
    growing.learn(40, reset_num_timesteps=False)  # refits at 30, 40, 50, 60
    assert _sizes(calls, "model") == [30, 60]


def test_a_damaged_schedule_in_a_zip_is_refused(tmp_path) -> None:
    agent = _pixel_agent(refit_growth=2.0)
    agent.save(tmp_path / "agent.zip")
    with zipfile.ZipFile(tmp_path / "agent.zip") as zin:
        members = {info.filename: zin.read(info.filename) for info in zin.infolist()}
    data = json.loads(members["data"])
    data["_last_main_fit_size"] = -3
    members["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(tmp_path / "bad.zip", "w") as zout:
        for name, content in members.items():
            zout.writestr(name, content)
    with pytest.raises(ValueError, match=r"_last_main_fit_size=-3 must be a whole number"):
        MPCAgent.load(tmp_path / "bad.zip", device="cpu")


# -- bad values ----------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [0.5, 0, -1.0, math.nan, math.inf, "1.25", None, True])
def test_bad_refit_growth_is_refused_with_the_fix(bad) -> None:
    with pytest.raises(ValueError, match=r"refit_growth=.* must be a finite number >= 1\.0.*1\.0"):
        MPCAgent("MLP", "Pendulum-v1", refit_growth=bad, device="cpu")


def test_numpy_and_int_refit_growth_are_accepted() -> None:
    for value in (np.float32(1.5), 2):
        agent = MPCAgent("MLP", "Pendulum-v1", refit_growth=value, device="cpu")
        assert type(agent.refit_growth) is float and agent.refit_growth == float(value)


# -- train_model(stages=...) -------------------------------------------------------------------
def test_train_model_later_stages_only(monkeypatch) -> None:
    calls = _spy(monkeypatch, fit=False)
    model = FrameAE((2, 16, 16), 1, hidden=16, dynamics_kwargs={"hidden": 16})
    ds = tiny_dataset(8)  # the fits are stubbed: only the recipe's stages matter
    history = recipes.train_model(model, ds, refit=True, stages="later")
    assert calls == [("dynamics", len(ds))]
    assert history and all(k.startswith("dynamics/") for e in history for k in e)
    calls.clear()
    recipes.train_model(model, ds, refit=True)  # "all", the default
    assert [name for name, _ in calls] == ["model", "dynamics"]

    mlp = MLP.for_spaces(gym.spaces.Box(-1, 1, (3,)), gym.spaces.Box(-1, 1, (1,)), hidden=16)
    calls.clear()
    assert recipes.train_model(mlp, ds, stages="later") == [] and calls == []
    with pytest.raises(ValueError, match=r"stages='first' is not one of \['all', 'later'\]"):
        recipes.train_model(model, ds, stages="first")
