"""fit() samples/s for E2C-pendulum (the paper's conv stack) at batch 256 vs a naive training
step written plainly here.

Run: ``.venv/bin/python benchmarks/bench_training.py [--quick]``; writes
``benchmarks/results/training.json``. Both are measured in the same run on the same data and model
architecture; the figure is the median over repeats.

What fit() does differently from the naive step: observations stay uint8 and are converted per
batch inside the model (the naive step keeps a float32 copy of the dataset, 4× the memory), one
encoder and one decoder pass over o_t and o_{t+1} together (inside E2C.loss, so both benefit), and
Adam's foreach update, and channels_last conv stacks (``ccmbrl.models.nets.MEMORY_FORMAT``; the
naive step gets them too since it uses the same model, so ``fit_contiguous_samples_per_s`` times
fit with the model put in the contiguous format by ``nets.set_memory_format``). torch.compile
was tried and not kept: about 7% faster per step here, with graph breaks at the ``.item()``
logging calls and ~6 s of compilation per model.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from _common import write_result

from ccmbrl.data import collect
from ccmbrl.models import E2C, nets, to_model_action
from ccmbrl.training import fit


def naive_samples_per_s(ds, batch_size: int, steps: int) -> float:
    """A plain loop: float32 copy of the data, per-sample Python batching, default Adam."""
    torch.manual_seed(0)
    model = E2C.for_env("ccmbrl/PixelPendulum-v1", architecture="auto")
    opt = torch.optim.Adam(model.parameters(), lr=3e-4)
    obs = ds.obs.float() / 255.0
    nxt = ds.next_obs.float() / 255.0
    act = to_model_action(ds.action_space, ds.action)
    n = len(obs)
    t0 = time.perf_counter()
    for step in range(steps):
        idx = [(step * batch_size + i) % n for i in range(batch_size)]
        batch = {
            "obs": torch.stack([obs[i] for i in idx]),
            "next_obs": torch.stack([nxt[i] for i in idx]),
            "action": torch.stack([act[i] for i in idx]),
        }
        loss, _ = model.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return steps * batch_size / (time.perf_counter() - t0)


def fit_samples_per_s(ds, batch_size: int, memory_format=nets.MEMORY_FORMAT) -> float:
    torch.manual_seed(0)
    model = nets.set_memory_format(
        E2C.for_env("ccmbrl/PixelPendulum-v1", architecture="auto"), memory_format
    )
    t0 = time.perf_counter()
    fit(model, ds, epochs=1, batch_size=batch_size, seed=0, log_images=False)
    return len(ds) / (time.perf_counter() - t0)


def main() -> None:
    """Measure, print and write the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small smoke run")
    args = parser.parse_args()
    batch_size, repeats = 256, (1 if args.quick else 3)
    n = batch_size * (2 if args.quick else 8)
    ds = collect("ccmbrl/PixelPendulum-v1", n, sampler="uniform", seed=0)
    naive, fast, contiguous = [], [], []
    for _ in range(repeats):
        naive.append(naive_samples_per_s(ds, batch_size, n // batch_size))
        fast.append(fit_samples_per_s(ds, batch_size))
        contiguous.append(fit_samples_per_s(ds, batch_size, torch.contiguous_format))
    result = {
        "batch_size": batch_size,
        "transitions": n,
        "repeats": repeats,
        "threads": torch.get_num_threads(),
        "naive_samples_per_s": statistics.median(naive),
        "fit_samples_per_s": statistics.median(fast),
        "fit_contiguous_samples_per_s": statistics.median(contiguous),
    }
    result["ratio"] = result["fit_samples_per_s"] / result["naive_samples_per_s"]
    result["channels_last_gain"] = (
        result["fit_samples_per_s"] / result["fit_contiguous_samples_per_s"]
    )
    print(json.dumps(result, indent=1))
    write_result("training", result)


if __name__ == "__main__":
    main()
