"""The wheel ships envs/ as ccmbrl.envs and agents/ as ccmbrl.agents, no top-level envs/agents."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel_names(tmp_path_factory) -> list[str]:
    # Build from a copy of the sources so the working tree gets no build/ or egg-info debris;
    # offline: the venv's setuptools builds the wheel itself (the "wheel" package is not needed).
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md"):
        if (ROOT / name).exists():
            shutil.copy(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in ("ccmbrl", "envs", "agents"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    out = tmp_path_factory.mktemp("dist")
    cmd = [
        sys.executable,
        "-m",
        "build",
        "--wheel",
        "--no-isolation",
        "--skip-dependency-check",
        "--outdir",
        str(out),
    ]
    done = subprocess.run([*cmd, str(src)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    (wheel,) = out.glob("ccmbrl-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        return zf.namelist()


def test_wheel_holds_envs_and_agents_inside_ccmbrl(wheel_names):
    assert "ccmbrl/envs/__init__.py" in wheel_names
    assert "ccmbrl/envs/renderers.py" in wheel_names
    assert "ccmbrl/agents/__init__.py" in wheel_names
    assert "ccmbrl/data.py" in wheel_names


def test_wheel_has_no_top_level_envs_or_agents(wheel_names):
    tops = {name.split("/")[0] for name in wheel_names}
    assert "envs" not in tops and "agents" not in tops
    top_level = [n for n in wheel_names if n.endswith(".dist-info/top_level.txt")]
    if top_level:  # setuptools writes it; only the ccmbrl import name may be listed
        assert all(name.startswith("ccmbrl") for name in tops if not name.endswith(".dist-info"))


def test_editable_install_maps_the_subpackages():
    import ccmbrl.agents
    import ccmbrl.envs

    assert Path(ccmbrl.envs.__file__).resolve().parent == ROOT / "envs"
    assert Path(ccmbrl.agents.__file__).resolve().parent == ROOT / "agents"
