"""ControllabilityLoss overhead per training step, for both Jacobian sources (target <= 10%).

Run: ``.venv/bin/python benchmarks/bench_losses.py [--quick]``; writes
``benchmarks/results/losses.json``. One step = E2C-pendulum loss at batch 256, plus the plugin,
backward and Adam step, exactly as fit() does it; medians over repeats, all in one run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from _common import write_result

from ccmbrl.losses import ControllabilityLoss
from ccmbrl.models import E2C


def step_seconds(plugin, batch, steps: int) -> float:
    """Median seconds of one optimisation step with (or without) ``plugin``."""
    torch.manual_seed(0)
    model = E2C((2, 48, 48), 1, architecture="auto")  # the paper's conv stack
    opt = torch.optim.Adam(model.parameters(), lr=3e-4, foreach=True)
    times = []
    for _ in range(steps + 2):
        t0 = time.perf_counter()
        loss, info = model.loss(batch)
        z = info.pop("_z")
        if plugin is not None:
            loss = loss + plugin(model, batch, z)[0]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return statistics.median(times[2:])  # the first two warm up


def main() -> None:
    """Measure, print and write the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small smoke run")
    args = parser.parse_args()
    steps = 3 if args.quick else 15
    g = torch.Generator().manual_seed(0)
    batch = {
        "obs": torch.randint(0, 256, (256, 2, 48, 48), dtype=torch.uint8, generator=g),
        "next_obs": torch.randint(0, 256, (256, 2, 48, 48), dtype=torch.uint8, generator=g),
        "action": torch.rand(256, 1, generator=g) * 2 - 1,
    }
    variants = {
        "none": None,
        "model_heads": ControllabilityLoss(beta=0.5),
        "autograd": ControllabilityLoss(beta=0.5, jacobian="autograd"),
        "autograd_log_min_eig": ControllabilityLoss(
            beta=0.5, jacobian="autograd", criterion="log_min_eig"
        ),
    }
    # interleave the variants so machine load drifts hit all of them alike
    samples: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(1 if args.quick else 3):
        for name, plugin in variants.items():
            samples[name].append(step_seconds(plugin, batch, steps))
    result = {f"{k}_step_s": statistics.median(v) for k, v in samples.items()}
    base = result["none_step_s"]
    for k in variants:
        if k != "none":
            result[f"{k}_overhead"] = result[f"{k}_step_s"] / base - 1.0
    print(json.dumps(result, indent=1))
    write_result("losses", result)


if __name__ == "__main__":
    main()
