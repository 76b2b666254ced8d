"""Issue 19: a world model without a decoder trains with ``fit`` / ``train_model`` (no image log,
no ``decode`` call) and plans inside ``MPCAgent``; recipes are declared stages."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

import ccmbrl  # noqa: F401  (registers the ccmbrl/ ids)
from ccmbrl.agents import MPCAgent
from ccmbrl.data import TransitionDataset
from ccmbrl.models import WorldModel
from ccmbrl.recipes import Stage, train_model
from ccmbrl.training import fit

PENDULUM = "ccmbrl/PixelPendulum-v1"


class TinyConsistency(WorldModel):
    """Decoder-free: linear encoder, residual dynamics and reward head; latent consistency plus
    reward error plus a variance hinge. ``decode_calls`` counts any attempt to decode."""

    has_reward = True

    def __init__(self, obs_shape: tuple[int, ...], action_dim: int, latent_dim: int = 3) -> None:
        super().__init__(obs_shape, action_dim, latent_dim)
        self.enc = nn.Linear(int(np.prod(obs_shape)), latent_dim)
        self.dyn = nn.Linear(latent_dim + action_dim, latent_dim)
        self.rew = nn.Linear(latent_dim + action_dim, 1)
        self.decode_calls = 0

    def decode(self, z: torch.Tensor) -> torch.Tensor:  # counted, then the base class's error
        self.decode_calls += 1
        return super().decode(z)

    @property
    def has_decoder(self) -> bool:  # decode is overridden above only to count the calls
        return False

    def encode(self, obs: torch.Tensor) -> torch.distributions.Normal:
        z = self.enc(self.preprocess(obs).flatten(-3))
        return torch.distributions.Normal(z, torch.full_like(z, 1e-6), validate_args=False)

    def _za(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        lead = torch.broadcast_shapes(z.shape[:-1], a.shape[:-1])
        return torch.cat([z.expand(*lead, z.shape[-1]), a.expand(*lead, a.shape[-1])], -1)

    def transition(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return z + self.dyn(self._za(z, a))

    def reward(self, z: torch.Tensor, a: torch.Tensor, z_next: torch.Tensor) -> torch.Tensor:
        return self.rew(self._za(z, a)).squeeze(-1)

    def loss(self, batch):
        z = self.encode(batch["obs"]).mean
        target = self.encode(batch["next_obs"]).mean.detach()
        consistency = ((self.transition(z, batch["action"]) - target) ** 2).mean()
        reward = ((self.reward(z, batch["action"], target) - batch["reward"]) ** 2).mean()
        variance = torch.relu(1 - (z.var(0) + 1e-4).sqrt()).mean()
        loss = consistency + reward + variance
        return loss, {"train/consistency": consistency.item(), "_z": z}


def _pixel_data(n: int = 64, shape=(2, 16, 16)) -> TransitionDataset:
    g = torch.Generator().manual_seed(0)
    return TransitionDataset.from_tensors(
        obs=torch.randint(0, 256, (n, *shape), dtype=torch.uint8, generator=g),
        next_obs=torch.randint(0, 256, (n, *shape), dtype=torch.uint8, generator=g),
        action=torch.rand(n, 1, generator=g) * 2 - 1,
        reward=-torch.rand(n, generator=g),
        terminated=torch.zeros(n, dtype=torch.bool),
        observation_space=gym.spaces.Box(0, 255, shape, np.uint8),
        action_space=gym.spaces.Box(-1.0, 1.0, (1,), np.float32),
    )


def test_decode_is_optional_with_a_clear_error():
    class NoDecoder(TinyConsistency):
        decode = WorldModel.decode  # the base class's: no decoder at all
        has_decoder = WorldModel.has_decoder

    model = NoDecoder((2, 16, 16), 1)
    assert not model.has_decoder
    with pytest.raises(NotImplementedError, match=r"NoDecoder has no decoder.*has_decoder"):
        model.decode(torch.zeros(1, 3))


def test_fit_trains_a_decoder_free_pixel_model_without_decoding(tmp_path):
    model = TinyConsistency((2, 16, 16), 1)
    before = [p.detach().clone() for p in model.parameters()]
    # a TensorBoard run: the image log is on for image models, and skipped for this one
    history = fit(model, _pixel_data(64), epochs=1, batch_size=16, seed=0, tensorboard_log=tmp_path)
    assert model.decode_calls == 0
    assert len(history) == 1 and np.isfinite(history[0]["train/loss"])
    assert history[0]["train/n_updates"] == 4.0
    assert any(not torch.equal(a, b) for a, b in zip(before, model.parameters()))
    assert list(tmp_path.glob("E2C_1/events.out.tfevents.*"))  # the run was logged

    # and through the recipe: one declared stage (the generic defaults), no decode either
    history = train_model(model, _pixel_data(64), epochs=1, batch_size=32, seed=0)
    assert len(history) == 1 and model.decode_calls == 0


def test_declared_stages_run_in_order_with_their_settings():
    calls: list[tuple[str, dict]] = []

    class TwoStage(TinyConsistency):
        def recipe_stages(self, *, refit: bool = False) -> list[Stage]:
            return [
                Stage("model", 1, 16, 1e-3, plugins=False),
                Stage("heads", 1 if refit else 2, 32, 5e-4, fit_kwargs=False, method="fit_heads"),
            ]

        def fit_heads(self, dataset, **kwargs):
            calls.append(("heads", kwargs))
            return [{"train/loss": 1.0, "epoch": float(e + 1)} for e in range(kwargs["epochs"])]

    model = TwoStage((2, 16, 16), 1)
    plugin = lambda model, batch, z: (torch.zeros(()), {"p/called": 1.0})  # noqa: E731
    history = train_model(model, _pixel_data(64), plugins=[plugin], seed=3, callback=None)
    assert [k for k in history[0] if k.startswith("p/")] == []  # no plugins in stage "model"
    assert [h["heads/epoch"] for h in history[1:]] == [1.0, 2.0]
    # the stage's own settings, the plugins, and no callback (fit_kwargs=False)
    expected = {"epochs": 2, "batch_size": 32, "lr": 5e-4, "plugins": [plugin], "seed": 3}
    assert [name for name, _ in calls] == ["heads"]
    assert calls[0][1] == {**expected, "progress_bar": False}
    assert len(train_model(model, _pixel_data(64), refit=True)) == 2  # 1 + 1 refit epochs


def test_bad_recipes_name_the_model_and_the_fix():
    class Empty(TinyConsistency):
        def recipe_stages(self, *, refit: bool = False) -> list[Stage]:
            return []

    class NoMethod(TinyConsistency):
        def recipe_stages(self, *, refit: bool = False) -> list[Stage]:
            return [Stage("model", 1, 16, 1e-3, method="fit_nothing")]

    with pytest.raises(TypeError, match=r"Empty\.recipe_stages\(\) returned \[\].*Stage"):
        train_model(Empty((2, 16, 16), 1), _pixel_data())
    with pytest.raises(TypeError, match=r"NoMethod .*'fit_nothing'.*implement fit_nothing"):
        train_model(NoMethod((2, 16, 16), 1), _pixel_data())
    with pytest.raises(ValueError, match=r"name='a/b'.*without '/'"):
        Stage("a/b", 1, 16, 1e-3)
    with pytest.raises(ValueError, match=r"method='not a name'"):
        Stage("model", 1, 16, 1e-3, method="not a name")
    with pytest.raises(ValueError, match=r"Stage 'model' has reinit=True but method=None"):
        Stage("model", 1, 16, 1e-3, reinit=True)


def test_a_decoder_free_model_plans_inside_mpc_agent():
    env = gym.make(PENDULUM)
    kwargs = dict(
        planner_kwargs={"num_samples": 16, "num_elites": 4, "iterations": 1}, horizon=3, seed=0
    )
    agent = MPCAgent(TinyConsistency, env, **kwargs)  # built through for_spaces
    assert type(agent.policy.world_model) is TinyConsistency
    assert agent.policy.objective_name == "return"  # its reward head, no goal image needed
    obs, _ = env.reset(seed=0)
    action, _ = agent.predict(obs, deterministic=True)
    assert env.action_space.contains(np.asarray(action, np.float32).reshape(1))
    agent = MPCAgent(TinyConsistency.for_env(env), env, **kwargs)  # or an instance
    action, _ = agent.predict(obs, deterministic=True)
    assert np.isfinite(action).all() and agent.policy.world_model.decode_calls == 0
    env.close()
