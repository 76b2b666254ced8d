"""The narrow seams between a model and training: the loss → ``fit`` (``_z``), the plugin hook."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

from ccmbrl.data import TransitionDataset
from ccmbrl.losses import ControllabilityLoss
from ccmbrl.models import WorldModel
from ccmbrl.training import evaluate, fit, model_loss


class _Linear(WorldModel):
    """A tiny linear model on 3-d state observations; ``forget`` drops ``_z`` from its info."""

    def __init__(self, forget: bool = False) -> None:
        super().__init__((3,), 1, 3)
        self.enc = nn.Linear(3, 3)
        self.A = nn.Linear(3, 3)
        self.B = nn.Linear(1, 3, bias=False)
        self.forget = forget

    def encode(self, obs):
        mu = self.enc(torch.as_tensor(obs, dtype=torch.float32))
        return torch.distributions.Normal(mu, torch.ones_like(mu))

    def decode(self, z):
        return z

    def transition(self, z, a):
        return self.A(z) + self.B(a)

    def loss(self, batch):
        z = self.encode(batch["obs"]).mean
        target = self.encode(batch["next_obs"]).mean.detach()
        loss = ((self.transition(z, batch["action"]) - target) ** 2).mean()
        info = {"train/mse": loss.item()}
        if not self.forget:
            info["_z"] = z
        return loss, info


def _dataset(n: int = 24) -> TransitionDataset:
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(n, 3, generator=g)
    return TransitionDataset.from_tensors(
        obs=obs,
        next_obs=obs + 0.1 * torch.randn(n, 3, generator=g),
        action=torch.rand(n, 1, generator=g) * 2 - 1,
        reward=torch.zeros(n),
        terminated=torch.zeros(n, dtype=torch.bool),
        observation_space=gym.spaces.Box(-np.inf, np.inf, (3,), np.float32),
        action_space=gym.spaces.Box(-1.0, 1.0, (1,), np.float32),
    )


def test_a_loss_without_latents_gets_an_error_naming_the_model_and_the_fix():
    with pytest.raises(TypeError, match=r'_Linear\.loss\(batch\).*info\["_z"\]'):
        fit(_Linear(forget=True), _dataset(), epochs=1, batch_size=8)
    with pytest.raises(TypeError, match="_Linear"):
        evaluate(_Linear(forget=True), _dataset())


def test_model_loss_splits_loss_info_and_latents():
    model = _Linear()
    batch = {"obs": torch.zeros(4, 3), "next_obs": torch.zeros(4, 3), "action": torch.zeros(4, 1)}
    loss, info, z = model_loss(model, batch)
    assert loss.dim() == 0 and z.shape == (4, 3) and z.requires_grad
    assert "_z" not in info and set(info) == {"train/mse"}


class _Counting:
    """A plugin that adds nothing and counts its calls and its after-step hooks."""

    def __init__(self) -> None:
        self.calls, self.steps, self.models = 0, 0, set()

    def __call__(self, model, batch, z):
        self.calls += 1
        return z.new_zeros(()), {"count/calls": float(self.calls)}

    def after_step(self, model):
        self.steps += 1
        self.models.add(id(model))


def test_after_step_runs_once_per_optimiser_step_with_the_model():
    model, plugin = _Linear(), _Counting()
    hist = fit(model, _dataset(24), plugins=[plugin], epochs=2, batch_size=8, seed=0)
    assert plugin.steps == plugin.calls == 6 == hist[-1]["train/n_updates"]
    assert plugin.models == {id(model)}
    evaluate(model, _dataset(24), plugins=[plugin])  # evaluation takes no optimiser steps
    assert plugin.steps == 6 and plugin.calls > 6


def test_auto_beta_moves_only_in_the_after_step_hook():
    model = _Linear()
    auto = ControllabilityLoss(beta="auto", target=50.0, beta_lr=0.01, jacobian="autograd")
    hist = fit(model, _dataset(24), plugins=[auto], epochs=1, batch_size=8, seed=0)
    assert auto.beta > 0  # the constraint is unmet (target far above): β rose with each step
    assert hist[-1]["controllability/beta"] < auto.beta  # each step logged the β it used
    before = auto.beta
    evaluate(model, _dataset(24), plugins=[auto])
    assert auto.beta == before
