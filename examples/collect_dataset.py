"""Collect a pixel dataset, save it, load it back memory-mapped, and look at a few samples.

    .venv/bin/python examples/collect_dataset.py --env ccmbrl/PixelPendulum-v1 --n 15000 \
        --out data/pendulum --png data/pendulum.png
"""

from __future__ import annotations

import argparse
import time

import matplotlib

matplotlib.use("Agg")  # files only, no display needed
import matplotlib.pyplot as plt  # noqa: E402

import ccmbrl  # noqa: E402,F401  (registers the ccmbrl/ ids)
from ccmbrl.data import TransitionDataset, collect  # noqa: E402


def main() -> None:
    """Collect, save, reload and plot."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="ccmbrl/PixelPendulum-v1", help="a pixel env id")
    parser.add_argument("--n", type=int, default=15_000, help="number of transitions")
    parser.add_argument("--sampler", default="uniform", choices=["uniform", "rollout"])
    parser.add_argument(
        "--dt", type=float, default=None, help="integration step (Pendulum, CartPole)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="data/pendulum", help="dataset directory")
    parser.add_argument("--png", default="data/pendulum.png", help="sample grid image")
    args = parser.parse_args()

    env_kwargs = {} if args.dt is None else {"dt": args.dt}
    start = time.perf_counter()
    ds = collect(
        args.env,
        args.n,
        sampler=args.sampler,
        seed=args.seed,
        progress_bar=True,
        env_kwargs=env_kwargs,
    )
    print(f"collected {len(ds)} transitions in {time.perf_counter() - start:.2f} s: {ds}")
    ds.save(args.out)
    ds = TransitionDataset.load(args.out)  # memory-mapped: nothing is read until used
    print(f"saved and reloaded {args.out}: obs {tuple(ds.obs.shape)} {ds.obs.dtype}")

    # Each row: previous frame, current frame, next frame; the title gives the true state.
    rows = 6
    fig, axes = plt.subplots(rows, 3, figsize=(4.5, 1.6 * rows))
    for r in range(rows):
        i = r * (len(ds) // rows)
        frames = [ds.obs[i, 0], ds.obs[i, -1], ds.next_obs[i, -1]]
        for c, (ax, img) in enumerate(zip(axes[r], frames)):
            ax.imshow(img.numpy(), cmap="gray", vmin=0, vmax=255)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(["previous", "current", "next"][c], fontsize=8)
        axes[r, 0].set_ylabel(" ".join(f"{v:+.2f}" for v in ds.state[i].tolist()), fontsize=6)
    fig.tight_layout()
    fig.savefig(args.png, dpi=120)
    print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
