"""Both install kinds: the wheel ships envs/ as ccmbrl.envs and agents/ as ccmbrl.agents (no
top-level envs/agents) and imports, also from a checkout's root; the editable install maps them;
Ray is an opt-in extra and the demo installs no dev tools."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> tuple[Path, Path]:
    """``(wheel, source copy)``."""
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
    return wheel, src


@pytest.fixture(scope="module")
def wheel_names(built) -> list[str]:
    with zipfile.ZipFile(built[0]) as zf:
        return zf.namelist()


def test_wheel_holds_every_source_module(wheel_names):
    # a new subpackage (ccmbrl/planning/, ...) must be listed in [tool.setuptools] packages
    expected = {f"ccmbrl/{p.relative_to(ROOT / 'ccmbrl').as_posix()}"
                for p in (ROOT / "ccmbrl").rglob("*.py")}  # fmt: skip
    for folder in ("envs", "agents"):
        expected |= {f"ccmbrl/{folder}/{p.relative_to(ROOT / folder).as_posix()}"
                     for p in (ROOT / folder).rglob("*.py")}  # fmt: skip
    missing = sorted(expected - set(wheel_names))
    assert not missing, f"not in the wheel (add the package to pyproject.toml): {missing}"


def test_wheel_holds_envs_and_agents_inside_ccmbrl(wheel_names):
    assert "ccmbrl/envs/__init__.py" in wheel_names
    assert "ccmbrl/envs/renderers.py" in wheel_names
    assert "ccmbrl/agents/__init__.py" in wheel_names
    assert "ccmbrl/data/__init__.py" in wheel_names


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


def _import_without_site(cwd: Path, *paths: Path) -> subprocess.CompletedProcess:
    """``import ccmbrl`` in a Python that sees only ``paths`` (no .pth files: no editable
    finder), started in ``cwd`` (which comes first on sys.path, as with ``python -c``)."""
    code = (  # ccmbrl.agents is found, not imported (that would import torch: slow)
        "import importlib.util, ccmbrl, ccmbrl.envs, gymnasium as gym; "
        "gym.make('ccmbrl/PixelPendulum-v1'); "
        "print(ccmbrl.__file__); print(ccmbrl.envs.__file__); "
        "print(importlib.util.find_spec('ccmbrl.agents').origin)"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(map(str, paths))}
    return subprocess.run([sys.executable, "-S", "-c", code], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)  # fmt: skip


def test_plain_install_imports_from_anywhere_and_from_the_checkout(built, tmp_path):
    wheel, src = built
    # a pure-Python wheel installs by unpacking it into site-packages: do that (pip would too)
    target = tmp_path / "site"
    with zipfile.ZipFile(wheel) as zf:
        zf.extractall(target)
    deps = Path(sysconfig.get_paths()["purelib"])
    # elsewhere: the installed package, with its own envs/ and agents/
    proc = _import_without_site(tmp_path, target, deps)
    assert proc.returncode == 0, proc.stderr[-2000:]
    files = [Path(line) for line in proc.stdout.split()]
    assert len(files) == 3 and all(f.is_relative_to(target / "ccmbrl") for f in files), files
    # in the checkout's root, whose ccmbrl/ shadows the installed one (the reported failure:
    # "cannot import name 'envs' from partially initialized module 'ccmbrl'")
    proc = _import_without_site(src, target, deps)
    assert proc.returncode == 0, proc.stderr[-2000:]
    pkg, envs, agents = (Path(line) for line in proc.stdout.split())
    assert pkg.parent == src / "ccmbrl" and envs.parent == src / "envs"
    assert agents.parent == src / "agents"


def _pyproject() -> dict:
    tomllib = pytest.importorskip("tomllib")  # Python ≥ 3.11
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_ray_is_an_opt_in_extra():
    extras = _pyproject()["project"]["optional-dependencies"]
    assert any(r.startswith("ray[tune]") for r in extras["ray"])
    runtime = _pyproject()["project"]["dependencies"]
    assert not any(r.startswith("ray") for r in runtime + extras["dev"])


def test_constraints_pin_every_runtime_dependency():
    lines = (ROOT / "constraints.txt").read_text().splitlines()
    pins = {line.split("==")[0].lower().replace("_", "-") for line in lines if "==" in line}
    for req in _pyproject()["project"]["dependencies"]:
        name = re.match(r"[A-Za-z0-9_.-]+", req).group(0).lower().replace("_", "-")
        assert name in pins, f"{name} is not pinned in constraints.txt"


def test_version_is_one_number():
    import ccmbrl

    assert _pyproject()["project"]["version"] == ccmbrl.__version__  # `ccmbrl --version`
