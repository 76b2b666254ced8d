"""Quiet logs: torchrl's storage line is not printed; pytest filters only third-party noise."""

import logging
import shutil
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from gymnasium import spaces

from ccmbrl.agents.buffer import make_replay_buffer, transitions

ROOT = Path(__file__).resolve().parents[1]


def _fill_new_buffer():
    obs_space = spaces.Box(0, 255, (2, 8, 8), np.uint8)
    act_space = spaces.Box(-2.0, 2.0, (1,), np.float32)
    buffer, folder = make_replay_buffer(16, 4)
    obs = np.zeros((3, 2, 8, 8), np.uint8)
    buffer.extend(transitions(obs_space, act_space, obs, np.zeros((3, 1)), obs, np.zeros(3),
                              np.zeros(3, bool)))  # fmt: skip
    shutil.rmtree(folder, ignore_errors=True)


def test_torchrl_storage_line_is_not_printed(capfd, monkeypatch):
    # torchrl's handler holds the stdout of its import time (pytest's): point it at this test's
    for handler in logging.getLogger("torchrl").handlers:
        if type(handler) is logging.StreamHandler:  # torchrl's console handler, not pytest's
            monkeypatch.setattr(handler, "stream", sys.stdout)
    _fill_new_buffer()
    out, err = capfd.readouterr()
    assert "LazyMemmapStorage" not in out + err and "\x1b[" not in out + err
    # the test can fail: without the filter torchrl prints the line (with ANSI codes)
    monkeypatch.setattr(logging.getLogger("torchrl"), "filters", [])
    _fill_new_buffer()
    out, err = capfd.readouterr()
    assert "Initialized LazyMemmapStorage" in out + err


def test_pytest_filters_only_third_party_warnings():
    tomllib = pytest.importorskip("tomllib")  # Python ≥ 3.11
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    filters = cfg["filterwarnings"]
    assert any("torch.jit.script" in f for f in filters)
    assert any("TqdmExperimentalWarning" in f for f in filters)
    assert all(f.startswith("ignore:") and "ccmbrl" not in f for f in filters)
    with warnings.catch_warnings(record=True) as seen:  # our own warnings are not filtered
        warnings.simplefilter("default")
        warnings.warn("ccmbrl: something", UserWarning, stacklevel=1)
    assert len(seen) == 1
