"""Issue 21, safe and resumable by default: in-progress work owned by a lock (also across PID
namespaces), a checksummed dataset header, symlinks refused, nested datasets refused, clear errors
for damaged zips and full disks."""

from __future__ import annotations

import errno
import io
import json
import os
import random
import shutil
import subprocess
import sys
import textwrap
import time
import zipfile
from pathlib import Path

import pytest
import torch
from helpers import tiny_dataset

import ccmbrl._atomic
from ccmbrl._atomic import atomic_write_text, is_stale, lock_path
from ccmbrl.agents.buffer import make_replay_buffer, remove_buffer_folder
from ccmbrl.data import HEADER_NAME, TransitionDataset
from ccmbrl.models import E2C, WorldModel

SHAPE = (2, 8, 8)
ROOT = Path(__file__).resolve().parents[1]
#: run lock holders in their own user + PID namespace where the kernel allows it (a container
#: sharing the folder: its pid is 1 there and invisible here); else in a plain child process
UNSHARE = ["unshare", "--map-root-user", "--pid", "--kill-child"]
_NAMESPACES = (
    shutil.which("unshare") is not None
    and subprocess.run([*UNSHARE, "true"], capture_output=True).returncode == 0
)


def _tiny(n: int = 6, seed: int = 0) -> TransitionDataset:
    meta = {"seed": seed, "dt": 0.05, "frames": 2, "sampler": "uniform"}
    return tiny_dataset(
        n, shape=SHAPE, seed=seed, reward=True, env_id="ccmbrl/PixelPendulum-v1", meta=meta
    )


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


# -- ownership by a lock, across PID namespaces ----------------------------------------------------
HOLDER = textwrap.dedent(
    """
    import os, sys, time
    from pathlib import Path
    from ccmbrl._atomic import OwnerLock
    from ccmbrl.agents.buffer import make_replay_buffer
    held = []
    for target in sys.argv[2:]:  # in-progress folders, owned as a writer owns them
        held.append(OwnerLock.acquire(target))
        Path(target).mkdir()
        (Path(target) / "obs.memmap").write_bytes(bytes(8))
    buffer, folder = make_replay_buffer(8, 4, root=sys.argv[1])  # an agent's buffer folder
    print(os.getpid(), folder, flush=True)
    time.sleep(120)
    """
)


def _start_holder(root: Path, targets: list[Path]) -> tuple[subprocess.Popen, int, Path]:
    prefix = UNSHARE if _NAMESPACES else []
    proc = subprocess.Popen(
        [*prefix, sys.executable, "-c", HOLDER, str(root), *map(str, targets)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    pid, folder = proc.stdout.readline().split()
    return proc, int(pid), Path(folder)


def _kill(proc: subprocess.Popen, paths: list[Path]) -> None:
    proc.kill()  # SIGKILL (with --kill-child, unshare's child is SIGKILLed too)
    proc.wait()
    deadline = time.time() + 10
    while not all(is_stale(p) for p in paths):  # the kernel drops the locks with the process
        assert time.time() < deadline, "the killed holder's locks were never released"
        time.sleep(0.05)


def test_live_writer_in_another_namespace_keeps_its_work_and_a_killed_ones_is_removed(tmp_path):
    dead = _dead_pid()
    path = _tiny().save(tmp_path / "ds")
    in_progress = [
        tmp_path / f".ds.tmp-{dead}-0badcafe",  # a pid that does not exist here
        path / f"v-{'ab' * 12}",
        path / f"v-{dead}-0badcafe",
        tmp_path / ".m.json.tmp-00c0ffee00c0ffee.tmp",
    ]
    proc, holder_pid, buffer_dir = _start_holder(tmp_path, in_progress)
    try:
        if _NAMESPACES:
            assert holder_pid == 1  # its own PID namespace: its pid means nothing here
        _tiny(n=5).save(path)  # concurrent saves and clean-ups by this process
        _tiny(n=4).save(path)
        atomic_write_text(tmp_path / "m.json", "{}")
        extra_buffer, extra = make_replay_buffer(8, 4, root=tmp_path)  # this process's
        assert all(p.is_dir() for p in [*in_progress, buffer_dir]), "a live writer's work went"
        assert len(TransitionDataset.load(path)) == 4  # its version folders do not disturb loads
    finally:
        _kill(proc, [*in_progress, buffer_dir])
    _tiny(n=3).save(path)
    atomic_write_text(tmp_path / "m.json", "{}")
    _, mine = make_replay_buffer(8, 4, root=tmp_path)
    gone = [*in_progress, buffer_dir]  # the lock decides, whatever pid the name carries
    assert not any(p.exists() or lock_path(p).exists() for p in gone)
    assert Path(extra).is_dir()  # held by this process: kept
    remove_buffer_folder(mine)
    remove_buffer_folder(extra)
    del extra_buffer
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "m.json"]
    assert sorted(p.name for p in path.iterdir())[0] == HEADER_NAME
    assert len(list(path.iterdir())) == 2 and len(TransitionDataset.load(path)) == 3


WORKER = textwrap.dedent(
    """
    import json, sys, time, torch, gymnasium as gym, numpy as np
    from ccmbrl.data import TransitionDataset
    path, seconds, me = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
    def ds(n):
        obs = torch.full((n, 2, 16, 16), n % 251, dtype=torch.uint8)
        return TransitionDataset.from_tensors(
            obs=obs, action=torch.full((n, 1), float(n)), next_obs=obs,
            observation_space=gym.spaces.Box(0, 255, (2, 16, 16), np.uint8),
            action_space=gym.spaces.Box(-2.0, 2.0, (1,), np.float32))
    variants = [ds(40 + me), ds(42 + me)]
    saves = loads = 0
    failures = []
    end, k = time.time() + seconds, 0
    while time.time() < end:
        k += 1
        try:
            variants[k % 2].save(path)
            saves += 1
        except Exception as e:
            failures.append(f"save: {type(e).__name__}: {e}")
        for _ in range(3):
            try:
                d = TransitionDataset.load(path)
                n = len(d)
                assert n in (40, 41, 42, 43), n
                assert bool((d.obs == n % 251).all()) and bool((d.action == n).all()), "mixed"
                loads += 1
            except Exception as e:
                failures.append(f"load: {type(e).__name__}: {e}")
    print(json.dumps(dict(saves=saves, loads=loads, failures=failures[:3], failed=len(failures))))
    """
)


def test_two_processes_saving_and_loading_one_dataset_never_fail(tmp_path):
    path = tmp_path / "shared"
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", WORKER, str(path), "4", str(me)],
            stdout=subprocess.PIPE,
            text=True,
            cwd=ROOT,
        )
        for me in (0, 1)
    ]
    reports = [json.loads(p.communicate(timeout=120)[0]) for p in procs]
    assert all(p.returncode == 0 for p in procs)
    for r in reports:
        assert r["failed"] == 0, f"{r['failed']} failed ({r['saves']} saves): {r['failures']}"
        assert r["saves"] > 5 and r["loads"] > 15
    _tiny().save(path)  # the last save leaves one version, and no leftover anywhere
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shared"]
    assert len(list(path.iterdir())) == 2 and len(TransitionDataset.load(path)) == 6


# -- the header's own checksum ---------------------------------------------------------------------
def _same(a: TransitionDataset, b: TransitionDataset) -> bool:
    return (
        a.env_id == b.env_id
        and a.meta == b.meta
        and a.observation_space == b.observation_space
        and a.action_space == b.action_space
        and len(a) == len(b)
        and sorted(a.td.keys()) == sorted(b.td.keys())
        and all(torch.equal(a.td[k], b.td[k]) for k in a.td.keys())  # noqa: SIM118
    )


def test_no_flipped_header_bit_changes_the_dataset_silently(tmp_path):
    path = _tiny().save(tmp_path / "ds")
    header = path / HEADER_NAME
    good = header.read_bytes()
    reference = TransitionDataset.load(path)
    assert json.loads(good)["header_checksum"].startswith("blake2b:")
    bits = random.Random(0).sample(range(len(good) * 8), 2000)
    refused = 0
    for bit in bits:
        damaged = bytearray(good)
        damaged[bit // 8] ^= 1 << (bit % 8)
        header.write_bytes(bytes(damaged))
        try:
            loaded = TransitionDataset.load(path, verify=False)
        except ValueError:
            refused += 1
            continue
        assert _same(loaded, reference), f"bit {bit} silently changed the dataset"
    header.write_bytes(good)
    assert refused > 1800  # almost every flip is refused; the rest changed nothing
    spec = json.loads(good)
    spec["meta"]["dt"] = 0.1  # a valid header whose content changed: refused by name
    header.write_text(json.dumps(spec))
    with pytest.raises(ValueError, match=r"ccmbrl_dataset.json' fails its checksum.*save or copy"):
        TransitionDataset.load(path)
    del spec["header_checksum"]
    header.write_text(json.dumps(spec))
    with pytest.raises(ValueError, match="lacks its 'header_checksum'"):
        TransitionDataset.load(path)


def test_format_2_datasets_load_with_their_blake2b_checksums_and_are_upgraded(tmp_path):
    """A dataset as the previous format wrote it: pid-named version, BLAKE2b, no header checksum."""
    import hashlib

    ds = _tiny()
    path = ds.save(tmp_path / "old")
    header = json.loads((path / HEADER_NAME).read_text())
    legacy = "v-4242-0123456789ab"
    (path / header["data_dir"]).rename(path / legacy)
    header.update(format_version=2, data_dir=legacy)
    del header["header_checksum"]
    for key in header["checksums"]:
        data = (path / legacy / f"{key}.memmap").read_bytes()
        header["checksums"][key] = f"blake2b:{hashlib.blake2b(data).hexdigest()}"
    (path / HEADER_NAME).write_text(json.dumps(header))
    assert _same(TransitionDataset.load(path), ds)
    reward = path / legacy / "reward.memmap"
    os.chmod(reward, 0o644)
    reward.write_bytes(bytes(reversed(reward.read_bytes())))
    with pytest.raises(ValueError, match="reward.memmap.*fails its checksum"):
        TransitionDataset.load(path)
    _tiny(n=4).save(path)  # replaced by a format-3 save; the old version goes with it
    new = json.loads((path / HEADER_NAME).read_text())
    assert new["format_version"] == 3 and not (path / legacy).exists()
    assert len(TransitionDataset.load(path)) == 4


# -- symlinks, nested datasets ---------------------------------------------------------------------
@pytest.mark.parametrize("what", ["header", "version folder", "array"])
def test_symlinks_inside_a_dataset_are_refused(tmp_path, what):
    path = _tiny().save(tmp_path / "ds")
    header = json.loads((path / HEADER_NAME).read_text())
    outside = tmp_path / "outside"
    version = path / header["data_dir"]
    if what == "header":
        (path / HEADER_NAME).rename(outside)
        (path / HEADER_NAME).symlink_to(outside)
        link = path / HEADER_NAME
    elif what == "version folder":
        version.rename(outside)
        version.symlink_to(outside, target_is_directory=True)
        link = version
    else:  # an outside file of the right size mapped into ``reward`` (as reported)
        link = version / "reward.memmap"
        outside.write_bytes(link.read_bytes())
        link.unlink()
        link.symlink_to(outside)
    for verify in (True, False):
        with pytest.raises(ValueError, match=f"{link.name}' is a symbolic link.*copy the dataset"):
            TransitionDataset.load(path, verify=verify)


def test_a_symlink_to_the_dataset_folder_itself_loads(tmp_path):
    path = _tiny().save(tmp_path / "ds")
    (tmp_path / "alias").symlink_to(path, target_is_directory=True)
    assert len(TransitionDataset.load(tmp_path / "alias")) == 6


def test_a_dataset_inside_another_datasets_folder_is_refused(tmp_path):
    outer = _tiny().save(tmp_path / "outer")
    for inner in (outer / "inner", outer / "a" / "b"):
        with pytest.raises(ValueError, match="is inside the saved dataset.*outside that folder"):
            _tiny(n=3).save(inner)
    assert sorted(p.name for p in outer.iterdir())[0] == HEADER_NAME
    assert len(list(outer.iterdir())) == 2 and len(TransitionDataset.load(outer)) == 6


# -- world-model files: damaged zips, full disks ---------------------------------------------------
def test_damaged_zip_structure_of_a_model_file_is_a_clear_error(tmp_path):
    path = E2C(SHAPE, 1).save(tmp_path / "m.pt")
    good = path.read_bytes()
    with zipfile.ZipFile(path) as z:
        offsets = [i.header_offset + 8 for i in z.infolist()]  # compression-method fields
    offsets += range(len(good) - 120, len(good))  # the central directory's end
    reference = WorldModel.load(path).state_dict()
    refused = 0
    for offset in offsets:
        damaged = bytearray(good)
        damaged[offset] ^= 0x5A
        path.write_bytes(bytes(damaged))
        try:
            state = WorldModel.load(path).state_dict()
        except ValueError as e:
            assert "m.pt" in str(e)
            refused += 1
            continue
        assert all(torch.equal(state[k], v) for k, v in reference.items())
    assert refused >= 10  # and every other flip changed nothing


class _FullDisk(io.FileIO):
    """A file that fails like a full disk once 4 KiB are written."""

    def write(self, b: bytes) -> int:  # type: ignore[override]
        if self.tell() + len(b) > 4096:
            raise OSError(errno.ENOSPC, "No space left on device")
        return super().write(b)


def test_model_save_on_a_full_disk_says_so_and_keeps_the_previous_file(tmp_path, monkeypatch):
    model = E2C(SHAPE, 1)
    path = model.save(tmp_path / "m.pt")
    before = path.read_bytes()
    monkeypatch.setattr(
        ccmbrl._atomic, "open", lambda file, mode, **kw: _FullDisk(file, "w"), raising=False
    )
    with pytest.raises(OSError, match=r"m.pt' \(No space left on device\).*previous file") as e:
        model.save(path)
    assert e.value.errno == errno.ENOSPC
    monkeypatch.undo()
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["m.pt"]
