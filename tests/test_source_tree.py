"""A copy of the checkout imports its own envs/ and agents/, whatever checkout is installed."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_a_copied_checkout_maps_its_own_envs_and_agents(tmp_path):
    for folder in ("ccmbrl", "envs", "agents"):
        shutil.copytree(
            ROOT / folder, tmp_path / folder, ignore=shutil.ignore_patterns("__pycache__")
        )
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    code = (
        "import ccmbrl, ccmbrl.envs, ccmbrl.agents; "
        "print(ccmbrl.envs.__file__); print(ccmbrl.agents.__file__)"
    )
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    # the editable install of this checkout (if any) must not win over the copy's own folders
    assert Path(out[0]).resolve() == (tmp_path / "envs" / "__init__.py").resolve()
    assert Path(out[1]).resolve() == (tmp_path / "agents" / "__init__.py").resolve()
