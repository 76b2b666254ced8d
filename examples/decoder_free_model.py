"""A decoder-free world model (TD-MPC-style latent consistency), trained with ``train_model`` and
planned with inside ``MPCAgent`` on the pixel pendulum's swing-up.

The loss has no reconstruction: the predicted next latent is pulled to a stop-gradient encoding of
the next observation, a reward head learns the env's reward, and a variance/covariance term
(VICReg) keeps the latent from collapsing to a constant.

python examples/decoder_free_model.py --n 15000   # 15 epochs (its recipe)
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import torch
from torch import nn

import ccmbrl  # noqa: F401  (registers ccmbrl/PixelPendulum-v1)
from ccmbrl import evaluation as ev
from ccmbrl.agents import MPCAgent
from ccmbrl.data import collect
from ccmbrl.models import WorldModel, register_model
from ccmbrl.models.frame_parts import SpatialSoftmaxEncoder
from ccmbrl.models.mlp import mlp
from ccmbrl.recipes import train_model


def _joined(z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """`[z, a]` over the broadcast batch shape of latents `(..., n)` and actions `(..., m)`."""
    lead = torch.broadcast_shapes(z.shape[:-1], a.shape[:-1])
    return torch.cat([z.expand(*lead, z.shape[-1]), a.expand(*lead, a.shape[-1])], -1)


@register_model
class LatentConsistency(WorldModel):
    """Keypoints of the last two frames → latent ``z``; ``z' = z + g([z, a])``; reward ``r(z, a)``.

    :param obs_shape: ``(frames >= 2, H, W)``
    :param action_dim: model-side action size ``m``
    :param latent_dim: latent size ``n``
    :param hidden: width of the hidden layers
    :param downsample: average-pool each frame by this factor before encoding
    :param reward_weight: weight of the (standardised) reward error
    :param variance_weight: weight of the hinge keeping each latent's batch std at >= 1
    :param covariance_weight: weight of the latents' squared off-diagonal covariances
    """

    has_reward = True
    train_defaults = {"epochs": 15, "batch_size": 256, "lr": 1e-3}

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        action_dim: int,
        latent_dim: int = 8,
        *,
        hidden: int = 256,
        downsample: int = 2,
        reward_weight: float = 1.0,
        variance_weight: float = 1.0,
        covariance_weight: float = 0.04,
    ) -> None:
        obs_shape = tuple(int(s) for s in obs_shape)
        if len(obs_shape) != 3 or obs_shape[0] < 2 or obs_shape[1] % downsample:
            raise ValueError(
                f"obs_shape={obs_shape} must be (frames >= 2, H, W) with H, W divisible by "
                f"downsample={downsample}: use a ccmbrl pixel env with frames=2"
            )
        super().__init__(obs_shape, action_dim, latent_dim)
        self.hidden, self.downsample = int(hidden), int(downsample)
        self.weights = (float(reward_weight), float(variance_weight), float(covariance_weight))
        frame = (obs_shape[1] // self.downsample, obs_shape[2] // self.downsample)
        self.keypoints = SpatialSoftmaxEncoder(frame, 16)
        self.head = mlp([32, self.hidden, latent_dim], "relu")
        self.dynamics = mlp([latent_dim + action_dim, self.hidden, self.hidden, latent_dim], "relu")
        self.reward_net = mlp([latent_dim + action_dim, self.hidden, 1], "relu")
        self.register_buffer("mean_frame", torch.zeros(frame[0] * frame[1]))
        self.register_buffer("reward_stats", torch.tensor([0.0, 1.0]))  # mean, std

    def config(self) -> dict[str, Any]:
        """JSON-serialisable constructor arguments."""
        r, v, c = self.weights
        return {
            **super().config(),
            "hidden": self.hidden,
            "downsample": self.downsample,
            "reward_weight": r,
            "variance_weight": v,
            "covariance_weight": c,
        }

    def _codes(self, frames: torch.Tensor) -> torch.Tensor:
        """Keypoint codes ``(..., F', 16)`` of frames ``(..., F', H, W)`` in [0, 1]."""
        pooled = nn.functional.avg_pool2d(frames.flatten(0, -3).unsqueeze(1), self.downsample)
        return self.keypoints(pooled.flatten(1).reshape(*frames.shape[:-2], -1) - self.mean_frame)

    def _latent(self, e_prev: torch.Tensor, e_now: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([e_prev, e_now], -1))

    def encode(self, obs: torch.Tensor) -> torch.distributions.Normal:
        """A point mass at the latent of the last two frames.

        :param obs: observations ``(..., F, H, W)``, uint8 or float in [0, 1]
        :return: Normal with batch shape ``(..., latent_dim)``
        """
        e = self._codes(self.preprocess(obs)[..., -2:, :, :])
        z = self._latent(e[..., 0, :], e[..., 1, :])
        return torch.distributions.Normal(z, torch.full_like(z, 1e-6), validate_args=False)

    def transition(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Residual next latent ``z + g([z, a])``.

        :param z: latents ``(..., n)``
        :param a: model-space actions ``(..., m)``
        :return: next latents ``(..., n)``
        """
        return z + self.dynamics(_joined(z, a))

    def reward(self, z: torch.Tensor, a: torch.Tensor, z_next: torch.Tensor) -> torch.Tensor:
        """Predicted env reward of the step (from ``z`` and ``a``: the pendulum's own form).

        :param z: latents ``(..., n)``
        :param a: model-space actions ``(..., m)``
        :param z_next: next latents (unused)
        :return: rewards ``(...)``
        """
        mean, std = self.reward_stats
        return self.reward_net(_joined(z, a)).squeeze(-1) * std + mean

    def prepare(self, data: Mapping[str, torch.Tensor]) -> None:
        """The mean frame (subtracted before the keypoints) and the reward's mean and std.

        :param data: the dataset's tensors
        """
        rows = torch.linspace(0, len(data["obs"]) - 1, min(len(data["obs"]), 4096)).long()
        frames = self.preprocess(data["obs"][rows])[:, -1:]
        self.mean_frame.copy_(nn.functional.avg_pool2d(frames, self.downsample).flatten(1).mean(0))
        r = data["reward"].float()
        self.reward_stats.copy_(torch.stack([r.mean(), r.std().clamp(min=1e-6)]))

    def loss(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, Any]]:
        """Latent consistency + reward error + variance/covariance regulariser; no decoder.

        :param batch: ``obs``, ``action``, ``next_obs``, ``reward``
        :return: ``(loss, info)``
        """
        frames = torch.cat(
            [self.preprocess(batch["obs"])[:, -2:], self.preprocess(batch["next_obs"])[:, -1:]], 1
        )
        e = self._codes(frames)  # o_{t-1}, o_t, o_{t+1}
        z, target = self._latent(e[:, 0], e[:, 1]), self._latent(e[:, 1], e[:, 2]).detach()
        consistency = nn.functional.mse_loss(self.transition(z, batch["action"]), target)
        mean, std = self.reward_stats
        r_pred = self.reward_net(_joined(z, batch["action"])).squeeze(-1)
        reward = nn.functional.mse_loss(r_pred, (batch["reward"].float() - mean) / std)
        variance = torch.relu(1.0 - (z.var(0) + 1e-4).sqrt()).mean()
        zc = z - z.mean(0)
        cov = zc.T @ zc / max(len(z) - 1, 1)
        covariance = (cov - torch.diag(torch.diag(cov))).pow(2).sum() / self.latent_dim
        rw, vw, cw = self.weights
        loss = consistency + rw * reward + vw * variance + cw * covariance
        return loss, {
            "train/consistency": consistency.item(),
            "train/reward_mse": reward.item(),
            "train/variance": variance.item(),
            "train/covariance": covariance.item(),
            "_z": z,
        }


def main() -> None:
    """Collect, train the decoder-free model, plan with it in ``MPCAgent``, score the swing-up."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=15_000, help="uniform transitions to train on")
    parser.add_argument("--epochs", type=int, default=None, help="default: the model's recipe")
    parser.add_argument("--starts", type=int, default=10, help="swing-up start states")
    parser.add_argument("--steps", type=int, default=50, help="steps per start")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest here)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    env = gym.make("ccmbrl/PixelPendulum-v1", dt=0.1)
    ds = collect(env, args.n, seed=args.seed)
    torch.manual_seed(args.seed)
    model = LatentConsistency.for_env(env)
    t = time.perf_counter()
    history = train_model(model, ds, seed=args.seed, epochs=args.epochs, progress_bar=True)
    train_s = time.perf_counter() - t
    last = {k: round(v, 4) for k, v in history[-1].items() if k.startswith("train/")}
    print(f"trained {len(history)} epochs in {train_s:.0f} s (no decoder): {last}")

    agent = MPCAgent(model, env, dataset=ds, seed=args.seed)  # iCEM on the predicted return
    protocol = ev.get_protocol("pendulum-swingup")
    t = time.perf_counter()
    res = ev.evaluate_controller(
        ev.PolicyController(agent), env, protocol, n_starts=args.starts, steps=args.steps
    )
    ms = 1000 * (time.perf_counter() - t) / (args.starts * args.steps)
    print(
        f"swing-up ({args.starts} starts x {args.steps} steps, dt 0.1): time in goal "
        f"{res['time_in_goal']:.3f}, return {res['return']:.1f}, {ms:.1f} ms/action "
        "(the other models' figures and the physical limit: docs/results.md)"
    )
    env.close()


if __name__ == "__main__":
    main()
