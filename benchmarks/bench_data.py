"""Dataset speed: ``collect()`` of 15k uniform pendulum transitions, save and load.

The baseline, measured in the same run, is the straightforward loop a user would write with
Gymnasium's own rendering chain: per transition, put the env in the state, render the two frames
through render → gray → resize → stack, and step (timed on a subset and scaled per transition).
Figures are medians over repeats. Writes benchmarks/results/data.json.

    .venv/bin/python benchmarks/bench_data.py [--quick]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from _common import write_result
from stable_baselines3.common.save_util import load_from_zip_file, save_to_zip_file

import ccmbrl
from ccmbrl.agents import MPCAgent
from ccmbrl.agents.archive import AgentArchive
from ccmbrl.data import TransitionDataset, collect
from ccmbrl.envs import PixelObservation, get_state_sampler, reset_to_state

TARGET_S = 1.0


def median_time(fn, repeats: int, clock=time.perf_counter) -> float:
    """Median time of ``fn()`` over ``repeats`` calls (wall clock, or e.g. process CPU time)."""
    times = []
    for _ in range(repeats):
        start = clock()
        fn()
        times.append(clock() - start)
    return statistics.median(times)


def gym_chain_per_transition(n: int) -> float:
    """Seconds per uniform transition through Gymnasium's render chain (the naive way)."""
    env = PixelObservation(gym.make("Pendulum-v1", render_mode="rgb_array"), size=(48, 48))
    rng = np.random.default_rng(0)
    states = get_state_sampler("Pendulum-v1")(rng, n)
    actions = rng.uniform(-2, 2, size=(n, 2, 1)).astype(np.float32)
    start = time.perf_counter()
    for s, (a0, a1) in zip(states, actions):
        reset_to_state(env, s)
        env.step(a0)  # the previous frame, one random action before the current state
        env.step(a1)
    return (time.perf_counter() - start) / n


def raw_save_load(ds: TransitionDataset, folder: Path, repeats: int) -> tuple[float, float]:
    """The raw formats' baseline: ``np.save`` of every array plus ``fsync`` (what a save must at
    least do to be durable), and ``np.load`` reading them all back (what a verified load must at
    least do: read every byte). Medians over ``repeats``."""
    arrays = {k: v.numpy() for k, v in ds.td.items()}
    folder.mkdir(parents=True, exist_ok=True)

    def save() -> None:
        for key, value in arrays.items():
            with open(folder / f"{key}.npy", "wb") as f:
                np.save(f, value)
                f.flush()
                os.fsync(f.fileno())

    def load() -> None:
        for key in arrays:
            np.load(folder / f"{key}.npy")

    return median_time(save, repeats), median_time(load, repeats)


def agent_save_load(folder: Path, repeats: int) -> dict[str, float]:
    """``MPCAgent.save`` / ``MPCAgent.load`` of the default pixel-pendulum agent against the raw
    format of an SB3 zip holding the same content: SB3's own ``save_to_zip_file`` of the agent's
    JSON data and policy weights, and ``load_from_zip_file`` reading them back (what any SB3 load
    does before it builds anything). Medians."""
    agent = MPCAgent(env="ccmbrl/PixelPendulum-v1", seed=0)
    folder.mkdir(parents=True, exist_ok=True)
    zip_path, raw_path = folder / "agent.zip", folder / "raw.zip"
    agent.save(zip_path)
    data, _, variables = load_from_zip_file(zip_path, print_system_info=False)
    # the same content: the agent zip keeps the world model's weights in their own member, which
    # load_from_zip_file does not read, so the baseline's policy.pth holds the whole state dict
    params = {"policy": agent.policy.state_dict()}

    def raw_save() -> None:
        save_to_zip_file(raw_path, data=data, params=params, pytorch_variables=variables)

    return {
        "agent_save_s": median_time(lambda: agent.save(zip_path), repeats),
        "agent_raw_save_s": median_time(raw_save, repeats),
        "agent_load_s": median_time(lambda: MPCAgent.load(zip_path), repeats),
        "agent_read_s": median_time(lambda: AgentArchive.read(zip_path), repeats),
        "agent_raw_load_s": median_time(lambda: load_from_zip_file(raw_path), repeats),
    }


def ratio_row(name: str, value: float, baseline: float, limit: float = 2.0) -> dict:
    """A summary row of ``value / baseline`` against the target ``<= limit``."""
    return dict(name=name, value=value / baseline, unit="x", target=f"<= {limit:g}",
                ok=bool(value <= limit * baseline))  # fmt: skip


def main() -> None:
    """Run the benchmark and write its JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one repeat, fewer baseline steps")
    args = parser.parse_args()
    n, repeats = 15_000, (1 if args.quick else 3)
    env_id = "ccmbrl/PixelPendulum-v1"

    collect(env_id, 200, seed=0)  # warm caches (renderer background, imports)
    t_collect = median_time(lambda: collect(env_id, n, seed=0), repeats)
    # CPU time of this process: what the machine's load from other jobs does not inflate
    cpu_collect = median_time(lambda: collect(env_id, n, seed=0), repeats, time.process_time)
    per_naive = gym_chain_per_transition(20 if args.quick else 100)
    t_naive = per_naive * n
    ds = collect(env_id, n, seed=0)
    with tempfile.TemporaryDirectory() as tmp:
        t_save = median_time(lambda: ds.save(Path(tmp) / "pendulum"), repeats)
        t_load = median_time(lambda: TransitionDataset.load(Path(tmp) / "pendulum"), repeats)
        t_load_unverified = median_time(
            lambda: TransitionDataset.load(Path(tmp) / "pendulum", verify=False), repeats
        )
        size_mb = sum(f.stat().st_size for f in (Path(tmp) / "pendulum").rglob("*.memmap")) / 1e6
        raw_save, raw_load = raw_save_load(ds, Path(tmp) / "raw", repeats)
        agent = agent_save_load(Path(tmp) / "agent", repeats)

    print(
        f"collect {n} uniform pendulum transitions: {t_collect:.3f} s wall, {cpu_collect:.3f} s "
        f"CPU (target <= {TARGET_S} s); load average {os.getloadavg()[0]:.1f} on "
        f"{os.cpu_count()} cores"
    )
    print(f"naive loop through Gymnasium's render chain: {t_naive:.1f} s (extrapolated)")
    print(f"speedup: {t_naive / t_collect:.0f}x")
    print(
        f"save {size_mb:.0f} MB: {t_save:.3f} s vs raw np.save+fsync {raw_save:.3f} s "
        f"({t_save / raw_save:.2f}x, target <= 2)"
    )
    print(
        f"load, checksums verified: {t_load:.4f} s vs raw np.load {raw_load:.4f} s "
        f"({t_load / raw_load:.2f}x, target <= 2); unverified (memory-mapped): "
        f"{t_load_unverified:.4f} s"
    )
    a_save, a_load = agent["agent_save_s"], agent["agent_load_s"]
    r_save, r_load = agent["agent_raw_save_s"], agent["agent_raw_load_s"]
    a_read = agent["agent_read_s"]
    print(
        f"agent zip (default pixel-pendulum agent): save {a_save:.3f} s vs SB3's "
        f"save_to_zip_file of the same weights {r_save:.3f} s ({a_save / r_save:.2f}x, target "
        f"<= 2); read (checked, no pickles) {a_read:.3f} s vs load_from_zip_file {r_load:.3f} s "
        f"({a_read / r_load:.2f}x, target <= 2); the whole load, which also rebuilds the agent "
        f"through its constructor, {a_load:.3f} s ({a_load / r_load:.2f}x)"
    )

    out = {
        "topic": "data",
        "command": "python benchmarks/bench_data.py" + (" --quick" if args.quick else ""),
        "quick": args.quick,
        "ccmbrl_version": ccmbrl.__version__,
        "python": sys.version.split()[0],
        "machine": platform.machine(),
        "repeats": repeats,
        "results": {
            "n": n,
            "collect_s": t_collect,
            "collect_cpu_s": cpu_collect,
            "load_average": os.getloadavg()[0],
            "cpu_count": os.cpu_count(),
            "naive_gym_chain_s": t_naive,
            "speedup": t_naive / t_collect,
            "save_s": t_save,
            "load_s": t_load,
            "load_unverified_s": t_load_unverified,
            "raw_save_s": raw_save,
            "raw_load_s": raw_load,
            **agent,
            "dataset_mb": size_mb,
        },
        "summary": [
            dict(
                name="collect 15k uniform pendulum (wall)",
                value=t_collect,
                unit="s",
                target=f"<= {TARGET_S}",
                ok=bool(t_collect <= TARGET_S),
            ),
            dict(
                name="collect 15k uniform pendulum (CPU)",
                value=cpu_collect,
                unit="s",
                target=f"<= {TARGET_S}",
                ok=bool(cpu_collect <= TARGET_S),
            ),
            dict(name="collect speedup vs gym chain loop", value=t_naive / t_collect, unit="x"),
            ratio_row("dataset save / raw np.save+fsync", t_save, raw_save),
            ratio_row("verified load / raw np.load", t_load, raw_load),
            ratio_row("agent zip save / SB3 save_to_zip_file", a_save, r_save),
            ratio_row("agent zip read / SB3 load_from_zip_file", a_read, r_load),
            dict(name="agent load (rebuilt) / load_from_zip_file", value=a_load / r_load, unit="x"),
        ],  # fmt: skip
    }
    write_result("data", out)


if __name__ == "__main__":
    main()
