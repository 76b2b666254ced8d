"""Issue 11, integrity and atomic replacement: checksums, damaged zips, concurrent readers,
leftovers of killed writers."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import tiny_agent_zip, tiny_dataset
from stable_baselines3.common import save_util

import ccmbrl  # noqa: F401
from ccmbrl.agents import MPCAgent
from ccmbrl.agents.buffer import make_replay_buffer, remove_buffer_folder
from ccmbrl.data import HEADER_NAME, TransitionDataset
from ccmbrl.models import E2C, WorldModel

SHAPE = (2, 16, 16)
BOX = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)
ROOT = Path(__file__).resolve().parents[1]


def _tiny(n: int = 16, seed: int = 0) -> TransitionDataset:
    return tiny_dataset(
        n, seed=seed, reward=True, env_id="ccmbrl/PixelPendulum-v1", meta={"seed": seed}
    )


def _flip(file: Path, offset: int) -> None:
    os.chmod(file, 0o644)
    with open(file, "r+b") as f:
        f.seek(offset)
        byte = f.read(1)
        f.seek(offset)
        f.write(bytes([byte[0] ^ 0x01]))


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


# -- checksums -------------------------------------------------------------------------------------
@pytest.mark.parametrize("key", ["obs", "action", "reward"])
def test_dataset_flipped_byte_fails_its_checksum(tmp_path, key):
    path = _tiny().save(tmp_path / "ds")
    header = json.loads((path / HEADER_NAME).read_text())
    assert header["checksums"][key].startswith("xxh3_128:")
    file = path / header["data_dir"] / f"{key}.memmap"
    _flip(file, file.stat().st_size // 2)
    with pytest.raises(ValueError, match=f"{key}.memmap.*fails its checksum"):
        TransitionDataset.load(path)
    assert len(TransitionDataset.load(path, verify=False)) == 16  # explicitly unverified


def _member_data_offset(path: Path, suffix: str) -> int:
    """File offset of the first byte of the (stored) zip member whose name ends in ``suffix``."""
    with zipfile.ZipFile(path) as z:
        info = next(i for i in z.infolist() if i.filename.endswith(suffix) and i.file_size > 16)
    with open(path, "rb") as f:
        f.seek(info.header_offset + 26)
        name_len, extra_len = np.frombuffer(f.read(4), dtype="<u2")
    return info.header_offset + 30 + int(name_len) + int(extra_len) + info.file_size // 2


def test_model_checkpoint_flipped_byte_fails_its_checksum(tmp_path):
    path = E2C(SHAPE, 1).save(tmp_path / "m.pt")
    WorldModel.load(path)  # intact: loads
    _flip(path, _member_data_offset(path, "data/0"))
    with pytest.raises(ValueError, match="m.pt.*(checksum|damaged)"):
        WorldModel.load(path)


def test_world_model_load_errors_name_the_file_and_problem(tmp_path):
    agent_like = tmp_path / "agent.zip"
    with zipfile.ZipFile(agent_like, "w") as z:
        z.writestr("data", "{}")
        z.writestr("policy.pth", b"")
    with pytest.raises(ValueError, match="agent zip.*MPCAgent.load"):
        WorldModel.load(agent_like)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file at all")
    with pytest.raises(ValueError, match="garbage.pt.*not a readable world-model file"):
        WorldModel.load(garbage)
    plain = tmp_path / "plain.pt"
    torch.save({"weights": torch.zeros(2)}, plain)
    with pytest.raises(ValueError, match="plain.pt.*not a ccmbrl world-model file"):
        WorldModel.load(plain)
    truncated = tmp_path / "truncated.pt"
    good = E2C(SHAPE, 1).save(tmp_path / "good.pt").read_bytes()
    truncated.write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match="truncated.pt"):
        WorldModel.load(truncated)


@pytest.fixture(scope="module")
def agent_zip(tmp_path_factory) -> Path:
    return tiny_agent_zip(tmp_path_factory.mktemp("agent") / "mpc.zip")


def test_agent_zip_bad_crc_is_reported_as_damage(agent_zip, tmp_path):
    bad = tmp_path / "bad.zip"
    bad.write_bytes(agent_zip.read_bytes())
    _flip(bad, _member_data_offset(bad, "policy.pth"))
    with pytest.raises(ValueError, match="policy.pth' fails the zip CRC check"):
        MPCAgent.load(bad)


def test_agent_zip_missing_member_is_named(agent_zip, tmp_path):
    partial = tmp_path / "partial.zip"
    with zipfile.ZipFile(agent_zip) as zin, zipfile.ZipFile(partial, "w") as zout:
        for info in zin.infolist():
            if info.filename != "policy.pth":
                zout.writestr(info.filename, zin.read(info.filename))
    with pytest.raises(ValueError, match=r"lacks the zip member\(s\) \['policy.pth'\]"):
        MPCAgent.load(partial)
    not_zip = tmp_path / "not.zip"
    not_zip.write_bytes(b"PK\x03\x04 and then nothing useful")
    with pytest.raises(ValueError, match="not.zip' is not a readable zip file"):
        MPCAgent.load(not_zip)


def test_agent_save_is_atomic_and_leaves_no_temporary(agent_zip, tmp_path, monkeypatch):
    agent = MPCAgent.load(agent_zip, device="cpu")
    target = tmp_path / "a"
    agent.save(target)  # SB3 adds .zip
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.zip"]
    before = target.with_suffix(".zip").read_bytes()

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    # fails in the middle of writing the zip (after its "data" member, at the first tensor file)
    monkeypatch.setattr(save_util.th, "save", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        agent.save(target)
    monkeypatch.undo()
    assert target.with_suffix(".zip").read_bytes() == before  # previous file untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.zip"]


# -- a reader never sees the dataset missing ---------------------------------------------------
WRITER = textwrap.dedent(
    """
    import sys, time, torch, gymnasium as gym, numpy as np
    from ccmbrl.data import TransitionDataset
    path, seconds = sys.argv[1], float(sys.argv[2])
    def ds(n):
        obs = torch.full((n, 2, 16, 16), n % 251, dtype=torch.uint8)
        return TransitionDataset.from_tensors(
            obs=obs, action=torch.zeros(n, 1), next_obs=obs,
            observation_space=gym.spaces.Box(0, 255, (2, 16, 16), np.uint8),
            action_space=gym.spaces.Box(-2.0, 2.0, (1,), np.float32))
    a, b = ds(40), ds(41)
    a.save(path)
    print("ready", flush=True)
    end, k = time.time() + seconds, 0
    while time.time() < end:
        (a if k % 2 else b).save(path)
        k += 1
    print(k, flush=True)
    """
)


def test_concurrent_loads_never_see_a_missing_or_mixed_dataset(tmp_path):
    path = tmp_path / "shared"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path), "2.5"],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    assert proc.stdout.readline().strip() == "ready"
    loads, failures = 0, []
    while proc.poll() is None:
        try:
            ds = TransitionDataset.load(path)
            n = len(ds)
            assert n in (40, 41) and bool((ds.obs == n % 251).all())  # never a mix
            loads += 1
        except ValueError as e:
            failures.append(str(e))
    saves = int(proc.stdout.readline())
    assert proc.wait() == 0
    assert not failures, f"{len(failures)} of {loads + len(failures)} loads failed: {failures[0]}"
    assert loads > 20 and saves > 20
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shared"]
    versions = [p.name for p in path.iterdir() if p.name != HEADER_NAME]
    assert len(versions) == 1  # the old versions were removed


# -- leftovers of killed writers ----------------------------------------------------------------
def test_save_removes_unowned_leftovers_and_old_style_ones_by_age(tmp_path):
    """Leftovers without a held lock go; names of older versions (a pid, no lock) only by age."""
    dead = _dead_pid()
    path = _tiny().save(tmp_path / "ds")
    unowned = [tmp_path / ".ds.tmp-0badcafe0badcafe", path / f"v-{'0b' * 12}"]
    for p in unowned:  # a killed writer's: its lock file is there, but nobody holds it
        p.mkdir()
        (p / "obs.memmap").write_bytes(b"\0" * 8)
        (p.parent / f".{p.name}.lock").write_bytes(b"")
    orphan_lock = tmp_path / "..ds.tmp-00c0ffee00c0ffee.lock"  # its leftover already renamed
    orphan_lock.write_bytes(b"")
    recent_legacy = [tmp_path / f".ds.tmp-{dead}-0badcafe", path / f"v-{dead}-0badcafe"]
    old_legacy = [tmp_path / f".ds.old-{dead}-00c0ffee", tmp_path / ".ds.tmp-1a2b3c4d"]
    for p in recent_legacy + old_legacy:
        p.mkdir()
    for p in old_legacy:
        os.utime(p, (time.time() - 7200, time.time() - 7200))
    _tiny(n=12).save(path)
    assert not any(p.exists() for p in [*unowned, *old_legacy, orphan_lock])
    assert not any((p.parent / f".{p.name}.lock").exists() for p in unowned)
    # a dead pid in the name is not evidence: an older writer may run in another PID namespace
    assert all(p.exists() for p in recent_legacy)
    assert len(TransitionDataset.load(path)) == 12


def test_version_one_datasets_still_load_and_are_replaced(tmp_path):
    """Datasets of the first format (flat tensordict folder) load, and a save upgrades them."""
    ds = _tiny()
    folder = tmp_path / "old"
    ds.td.memmap(prefix=folder)
    header = ds._header()
    header["format_version"] = 1
    (folder / HEADER_NAME).write_text(json.dumps(header))
    loaded = TransitionDataset.load(folder)
    assert torch.equal(loaded.obs, ds.obs)
    _tiny(n=10).save(folder)
    assert sorted(p.suffix for p in folder.iterdir()) == ["", ".json"]  # header + one version
    assert len(TransitionDataset.load(folder)) == 10


def test_replay_buffer_folders_are_owned_by_a_lock(tmp_path):
    legacy = tmp_path / f"ccmbrl_mpc_buffer_pid{_dead_pid()}_abc"  # older versions': by age
    legacy.mkdir()
    unowned = tmp_path / "ccmbrl_mpc_buffer_0badcafe"  # a killed agent's: lock file, no holder
    unowned.mkdir()
    (unowned / "obs.memmap").write_bytes(b"\0" * 8)
    (tmp_path / ".ccmbrl_mpc_buffer_0badcafe.lock").write_bytes(b"")
    buffer, folder = make_replay_buffer(8, 4, root=tmp_path)
    assert Path(folder).parent == tmp_path and Path(folder).name.startswith("ccmbrl_mpc_buffer_")
    assert not unowned.exists() and legacy.exists()
    assert (tmp_path / f".{Path(folder).name}.lock").exists()
    _, other = make_replay_buffer(8, 4, root=tmp_path)  # this process's live buffer stays
    assert Path(folder).is_dir() and Path(other).is_dir()
    remove_buffer_folder(folder)
    assert not Path(folder).exists() and not (tmp_path / f".{Path(folder).name}.lock").exists()
    del buffer
