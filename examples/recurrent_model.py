"""A recurrent (RSSM-style) world model trained on sequence windows and planned with inside
``MPCAgent`` on the pixel pendulum's swing-up, its belief carried from step to step.

The belief is a deterministic GRU state ``h`` (PlaNet's deterministic path, no stochastic part):
``transition(h, a)`` is the prior (what the planner imagines), ``update(h, obs, a)`` the
posterior ``GRU_post(e(obs), transition(h, a))``, fed the encoded frame and the previous action.
The loss has no decoder: on windows of ``L`` steps, the prior rolled out from every posterior is
pulled to the later (stop-gradient) posteriors, a reward head learns the reward along those
imagined steps, and a variance term keeps the states from collapsing.

python examples/recurrent_model.py --n 15000   # rollouts of pink-noise actions, 10 epochs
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
from ccmbrl.agents.exploration import ColoredActionSampler
from ccmbrl.data import collect
from ccmbrl.models import WorldModel, register_model
from ccmbrl.models.mlp import mlp
from ccmbrl.recipes import train_model


@register_model
class RecurrentLatent(WorldModel):
    """GRU belief ``h`` over frames and actions; reward head ``r(h, a)``; no decoder.

    :param obs_shape: ``(frames, H, W)`` with even ``H``, ``W``
    :param action_dim: model-side action size ``m``
    :param latent_dim: size ``n`` of the GRU state (the latent planned in)
    :param embed: size of a frame's code
    :param hidden: width of the hidden layers
    :param variance_weight: weight of the hinge keeping each state's batch std at >= 0.5
    """

    has_reward = True
    is_recurrent = True
    sequence_length = 8
    train_defaults = {"epochs": 10, "batch_size": 64, "lr": 1e-3}

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        action_dim: int,
        latent_dim: int = 32,
        *,
        embed: int = 64,
        hidden: int = 128,
        variance_weight: float = 1.0,
    ) -> None:
        super().__init__(obs_shape, action_dim, latent_dim)
        f, h, w = self.obs_shape
        if h % 2 or w % 2:
            raise ValueError(f"obs_shape={obs_shape} needs even H and W: use a ccmbrl pixel env")
        self.embed, self.hidden, self.variance_weight = int(embed), int(hidden), variance_weight
        conv = nn.Sequential(nn.Conv2d(f, 16, 3, 2), nn.ReLU(), nn.Conv2d(16, 32, 3, 2), nn.ReLU())
        size = conv(torch.zeros(1, f, h // 2, w // 2)).numel()
        self.encoder = nn.Sequential(
            conv, nn.Flatten(), nn.Linear(size, self.embed), nn.LayerNorm(self.embed)
        )
        self.prior_in = mlp([latent_dim + action_dim, self.hidden], "elu")
        self.prior = nn.GRUCell(self.hidden, latent_dim)
        self.posterior = nn.GRUCell(self.embed, latent_dim)
        self.reward_net = mlp([latent_dim + action_dim, self.hidden, self.hidden, 1], "elu")
        self.register_buffer("reward_stats", torch.tensor([0.0, 1.0]))  # mean, std
        self.register_buffer("mean_frame", torch.zeros(f, h // 2, w // 2))
        self.register_buffer("pixel_std", torch.ones(()))

    def config(self) -> dict[str, Any]:
        """JSON-serialisable constructor arguments."""
        extra = {"embed": self.embed, "hidden": self.hidden}
        return {**super().config(), **extra, "variance_weight": self.variance_weight}

    def code(self, obs: torch.Tensor) -> torch.Tensor:
        """Frame codes ``(..., embed)`` of observations ``(..., F, H, W)``."""
        x = self.preprocess(obs)
        pooled = nn.functional.avg_pool2d(x.reshape(-1, *x.shape[-3:]), 2)
        centred = (pooled - self.mean_frame) / self.pixel_std  # the background is zero
        return self.encoder(centred).reshape(*x.shape[:-3], self.embed)

    def transition(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """The prior: next GRU state from state ``(..., n)`` and model action ``(..., m)``."""
        lead = torch.broadcast_shapes(z.shape[:-1], a.shape[:-1])
        za = torch.cat([z.expand(*lead, z.shape[-1]), a.expand(*lead, a.shape[-1])], -1)
        za = za.reshape(-1, za.shape[-1])
        return self.prior(self.prior_in(za), za[:, : self.latent_dim]).reshape(*lead, -1)

    def _post(self, h: torch.Tensor, e: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.posterior(e, self.transition(h, a))

    def update(self, belief: torch.Tensor, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The posterior GRU state after seeing ``obs`` having taken ``action`` from ``belief``."""
        return self._post(belief, self.code(obs), action)

    def encode(self, obs: torch.Tensor) -> torch.distributions.Normal:
        """The one-step posterior from a fresh belief (a point mass), batch shape ``(B, n)``."""
        h0 = self.init_belief(len(obs))
        z = self.update(h0, obs, torch.zeros(len(obs), self.action_dim, device=self.device))
        return torch.distributions.Normal(z, torch.full_like(z, 1e-6), validate_args=False)

    def _reward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        lead = torch.broadcast_shapes(z.shape[:-1], a.shape[:-1])
        za = torch.cat([z.expand(*lead, z.shape[-1]), a.expand(*lead, a.shape[-1])], -1)
        return self.reward_net(za).squeeze(-1)  # standardised

    def reward(self, z: torch.Tensor, a: torch.Tensor, z_next: torch.Tensor) -> torch.Tensor:
        """Predicted env reward of the step from state ``z`` with action ``a``."""
        mean, std = self.reward_stats
        return self._reward(z, a) * std + mean

    def prepare(self, data: Mapping[str, torch.Tensor]) -> None:
        """The mean frame and pixel std (frame codes see the pendulum, not the background), and
        the reward's mean and std (the head predicts standardised rewards)."""
        rows = torch.linspace(0, len(data["obs"]) - 1, min(len(data["obs"]), 4096)).long()
        pooled = nn.functional.avg_pool2d(self.preprocess(data["obs"][rows]), 2)
        self.mean_frame.copy_(pooled.mean(0))
        self.pixel_std.copy_((pooled - self.mean_frame).std().clamp(min=1e-3))
        r = data["reward"].float()
        self.reward_stats.copy_(torch.stack([r.mean(), r.std().clamp(min=1e-6)]))

    def loss(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, Any]]:
        """Multi-step latent consistency + reward along the imagined steps + variance hinge.

        :param batch: windows ``(B, L, ...)`` of ``obs``, ``action``, ``next_obs``, ``reward``
        :return: ``(loss, info)``; ``info["_z"]`` holds the posteriors of ``obs`` ``(B, L, n)``
        """
        if batch["obs"].dim() != len(self.obs_shape) + 2:
            raise ValueError(
                f"batch obs of shape {tuple(batch['obs'].shape)} is not (B, L, F, H, W) windows: "
                "train with fit (it draws windows of sequence_length steps) on rollout data"
            )
        a, L = batch["action"], batch["action"].shape[1]
        e = self.code(torch.cat([batch["obs"], batch["next_obs"][:, -1:]], 1))
        h, prev, posts = self.init_belief(len(a)), torch.zeros_like(a[:, 0]), []
        for t in range(L + 1):  # filter the window, as the controller filters an episode
            h = self._post(h, e[:, t], prev)
            posts.append(h)
            if t < L:
                prev = a[:, t]
        post = torch.stack(posts, 1)
        target, z = post.detach(), post[:, :L]
        mean, std = self.reward_stats
        r = (batch["reward"].float() - mean) / std
        consistency = reward = torch.zeros((), device=post.device)
        for j in range(L):  # z[:, t]: imagined state t + j from the posterior t
            reward = reward + nn.functional.mse_loss(self._reward(z, a[:, j:]), r[:, j:]) / L
            z = self.transition(z, a[:, j:])
            consistency = consistency + nn.functional.mse_loss(z, target[:, j + 1 :]) / L
            z = z[:, :-1]
        variance = torch.relu(0.5 - (post.flatten(0, 1).var(0) + 1e-4).sqrt()).mean()
        loss = consistency + reward + self.variance_weight * variance
        return loss, {
            "train/consistency": consistency.item(),
            "train/reward_mse": reward.item(),
            "train/variance": variance.item(),
            "_z": post[:, :L],
        }


def main() -> None:
    """Collect rollouts, train the recurrent model, plan with it in ``MPCAgent``, score."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=15_000, help="rollout transitions to train on")
    parser.add_argument("--epochs", type=int, default=None, help="default: the model's recipe")
    parser.add_argument("--starts", type=int, default=10, help="swing-up start states")
    parser.add_argument("--steps", type=int, default=50, help="steps per start")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest here)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    env = gym.make("ccmbrl/PixelPendulum-v1", dt=0.1)
    noise = ColoredActionSampler(env.action_space, 1.0, 1, args.seed)  # pink: it pumps energy
    ds = collect(
        env, args.n, sampler="rollout", policy=lambda obs: noise.sample()[0], seed=args.seed
    )
    windows = ds.sequences(RecurrentLatent.sequence_length)
    print(f"{len(ds)} rollout transitions, {len(windows)} windows of 8 consecutive steps")
    torch.manual_seed(args.seed)
    model = RecurrentLatent.for_env(env)
    t = time.perf_counter()
    history = train_model(model, ds, seed=args.seed, epochs=args.epochs, progress_bar=True)
    train_s = time.perf_counter() - t
    last = {k: round(v, 4) for k, v in history[-1].items() if k.startswith("train/")}
    print(f"trained {len(history)} epochs in {train_s:.0f} s on windows: {last}")

    agent = MPCAgent(model, env, dataset=ds, seed=args.seed)  # iCEM on the predicted return
    protocol = ev.get_protocol("pendulum-swingup")
    t = time.perf_counter()
    res = ev.evaluate_controller(
        ev.PolicyController(agent), env, protocol, n_starts=args.starts, steps=args.steps
    )
    ms = 1000 * (time.perf_counter() - t) / (args.starts * args.steps)
    print(
        f"swing-up ({args.starts} starts x {args.steps} steps, dt 0.1, belief carried): time in "
        f"goal {res['time_in_goal']:.3f}, return {res['return']:.1f}, {ms:.1f} ms/action "
        "(the other models' figures and the physical limit: docs/results.md)"
    )
    env.close()


if __name__ == "__main__":
    main()
