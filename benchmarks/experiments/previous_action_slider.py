"""Does ``FrameAE(previous_action=True)`` fix an env of one's own whose frames show a push one
step late, and cost nothing where they do not? A test away from the cart-pole (issue 17).

The env is the slider of ``examples/custom_pixel_env.py`` (a point mass on a rail, a moving
square), which ccmbrl does not ship, in two versions that differ in the integrator only:
semi-implicit Euler (``v ← v + τ a``, then ``x ← x + τ v``: the next frame shows the push) and
explicit Euler (``x ← x + τ v`` with the old velocity, as Gymnasium's CartPole: the next frame
does not). Each row trains FrameAE from uniform pixel data (the default recipe) with and without
the previous action in the latent, then scores the return over Gymnasium-style episodes.

python benchmarks/experiments/previous_action_slider.py --n 5000 --seeds 0,1
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from ccmbrl import experiment as xp
from ccmbrl.envs import box_sampler, register_pixel_env, register_state_sampler
from ccmbrl.stats import bootstrap_paired

_EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "custom_pixel_env.py"
_spec = importlib.util.spec_from_file_location("custom_pixel_env", _EXAMPLE)
example = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(example)


class ExplicitSlider(example.Slider):
    """The slider integrated with explicit Euler: the position moves with the old velocity."""

    def step(self, action: np.ndarray) -> tuple:  # the base env's signature
        """Explicit Euler step; the rail's ends stop the mass."""
        x, v = self.state
        x_new = float(np.clip(x + self.dt * v, -1.0, 1.0))
        v_new = float(np.clip(v + self.dt * float(np.clip(action[0], -1, 1)), -1.0, 1.0))
        self.state = np.array([x_new, v_new])
        return self.state.copy(), -((x_new - 0.5) ** 2), False, False, {}


ENVS = {"semi-implicit": ("user/Slider-v0", example.Slider),
        "explicit": ("user/ExplicitSlider-v0", ExplicitSlider)}  # fmt: skip


def register() -> None:
    """Both sliders and their pixel versions, with a state box for uniform data."""
    for base, cls in ENVS.values():
        if base not in gym.registry:
            gym.register(base, entry_point=cls, max_episode_steps=30)
        pixel = base.replace("/", "/Pixel")
        if pixel not in gym.registry:
            register_pixel_env(pixel, base, size=(32, 32), renderer=example.render_slider)
        register_state_sampler(base, box_sampler([-1.0, -1.0], [1.0, 1.0]))


def main() -> None:
    """Train and score each (integrator, model) row for each seed; print a table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=5000, help="uniform training transitions")
    parser.add_argument("--seeds", default="0", help="comma-separated seeds")
    parser.add_argument("--episodes", type=int, default=10, help="scored episodes per row")
    parser.add_argument("--integrators", default="semi-implicit,explicit")
    args = parser.parse_args()
    torch.set_num_threads(1)
    register()
    rows = []
    for name in args.integrators.split(","):
        pixel_id = ENVS[name][0].replace("/", "/Pixel")
        for seed in [int(s) for s in args.seeds.split(",")]:
            base = xp.ExperimentSpec(
                env=xp.EnvSpec(pixel_id),
                data=xp.DataSpec(n=args.n),
                protocol=xp.ProtocolSpec("episodes", n_starts=args.episodes),
                seeds=[seed],
            )
            env = xp.make_env(base)
            ds = xp.make_dataset(base, env)
            random = xp.score(base.override("model.name=random"), None, env)
            row = {"integrator": name, "seed": seed, "random": random["return"]}
            for label, kwargs in (("frames", {}), ("previous_action", {"previous_action": True})):
                spec = base.override("model.kwargs=" + json.dumps(kwargs))
                model = xp.build_model(spec, env)
                t0 = time.perf_counter()
                xp.train(spec, model, ds)
                row[f"{label}_train_s"] = time.perf_counter() - t0
                row[label] = xp.score(spec, model, env)["return"]
                print(row, flush=True)
            rows.append(row)
            env.close()
    print(f"{'integrator':14} {'seed':>4} {'random':>8} {'frames':>8} {'prev. action':>12}")
    for r in rows:
        print(f"{r['integrator']:14} {r['seed']:>4} {r['random']:8.3f} {r['frames']:8.3f} "
              f"{r['previous_action']:12.3f}")  # fmt: skip
    for name in args.integrators.split(","):
        paired = {k: np.array([[r[k]] for r in rows if r["integrator"] == name])
                  for k in ("frames", "previous_action")}  # fmt: skip
        est, lo, hi = paired_gain(paired)
        print(f"{name}: previous action − frames, mean over {len(paired['frames'])} seeds "
              f"{est:+.2f}, 95% bootstrap interval over seeds [{lo:+.2f}, {hi:+.2f}]")  # fmt: skip


def paired_gain(returns: dict[str, np.ndarray]) -> tuple[float, float, float]:
    """Mean paired return gain of the previous action over the frames alone, with a percentile
    bootstrap interval over seeds (:func:`ccmbrl.stats.bootstrap_paired`).

    :param returns: ``frames`` and ``previous_action``, each ``(n_seeds, 1)`` mean returns
    :return: ``(estimate, low, high)``
    """

    def gain(m: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {"gain": (m["previous_action"] - m["frames"]).mean(axis=(1, 2))}

    return bootstrap_paired(returns, gain)["gain"]


if __name__ == "__main__":
    main()
