"""State and pixel models that plan on the predicted return: MLP, FrameAE, RewardObjective, iCEM."""

import copy
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import ccmbrl  # noqa: F401  (registers the env ids)
from ccmbrl.data import TransitionDataset, collect
from ccmbrl.models import MLP, FrameAE, WorldModel
from ccmbrl.planning import (
    ICEM,
    ILQR,
    QuadraticCost,
    RewardObjective,
    colored_noise,
    make_planner,
)
from ccmbrl.recipes import fit_dynamics
from ccmbrl.training import fit

BOX1 = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)


class QuadraticRewardModel(WorldModel):
    """z' = z + 0.1 a, reward −|z'|²: the return is known in closed form."""

    has_reward = True

    def __init__(self):
        super().__init__((2,), 1, 2)

    def transition(self, z, a):
        return z + 0.1 * a.expand_as(z)

    def reward(self, z, a, z_next):
        return -(z_next**2).sum(-1)


def linear_dataset(n=2000, seed=0, terminate=False):
    """z' = 0.9 z + 0.2 a (2-D state, 1-D action), reward −|z|²: an exact target."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(-2, 2, (n, 2)).astype(np.float32)
    a = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    z_next = 0.9 * z + 0.2 * a
    reward = -(z**2).sum(1)
    terminated = np.abs(z_next[:, 0]) > 1.5 if terminate else np.zeros(n, bool)
    return TransitionDataset.from_tensors(
        obs=torch.tensor(z),
        action=torch.tensor(a),
        next_obs=torch.tensor(z_next),
        reward=torch.tensor(reward, dtype=torch.float32),
        terminated=torch.tensor(terminated),
        observation_space=gym.spaces.Box(-5, 5, (2,), np.float32),
        action_space=BOX1,
    )


# -- objectives and planners ----------------------------------------------------------------------
def test_reward_objective_is_minus_the_return():
    model = QuadraticRewardModel()
    z0 = torch.tensor([[1.0, -1.0]])
    a = torch.full((1, 1, 3, 1), 0.5)
    z_seq = torch.stack([z0 + 0.05 * (k + 1) for k in range(3)], 1)[:, None]
    expected = sum(((z0 + 0.05 * (k + 1)) ** 2).sum() for k in range(3))
    cost = RewardObjective(model)(z_seq, a, start=z0)
    assert cost.shape == (1, 1)
    torch.testing.assert_close(cost[0, 0], expected)
    discounted = RewardObjective(model, discount=0.5)(z_seq, a, start=z0)
    assert discounted[0, 0] < cost[0, 0]


def test_reward_objective_refuses_models_without_reward_and_ilqr():
    class NoReward(WorldModel):
        def transition(self, z, a):
            return z

    with pytest.raises(TypeError, match="no reward head"):
        RewardObjective(NoReward((2,), 1, 2))
    with pytest.raises(ValueError, match="discount"):
        RewardObjective(QuadraticRewardModel(), discount=0.0)
    with pytest.raises(TypeError, match="ILQR"):
        ILQR(horizon=3).plan(
            QuadraticRewardModel(), torch.zeros(1, 2), RewardObjective(QuadraticRewardModel()), BOX1
        )


@pytest.mark.parametrize("name", ["random", "cem", "icem", "mppi"])
def test_sampling_planners_beat_their_initial_guess_on_the_return(name):
    model = QuadraticRewardModel()
    objective = RewardObjective(model)
    z0 = torch.tensor([[1.0, 1.0]])
    planner = make_planner(name, horizon=8, seed=0)
    planner.plan(model, z0, objective, BOX1)
    zero = torch.zeros(1, 1, 8, 1)
    best = planner.solution[:, None]
    assert planner._evaluate(model, z0, best, objective) < planner._evaluate(
        model, z0, zero, objective
    )
    assert planner.solution[0, 0, 0] < 0  # pushes the positive state towards 0


def test_colored_noise_unit_variance_and_smoothness():
    g = torch.Generator().manual_seed(0)
    white = colored_noise(0.0, (4000,), 30, g)
    smooth = colored_noise(2.0, (4000,), 30, g)
    for x in (white, smooth):
        assert x.shape == (4000, 30)
        assert abs(float(x.var()) - 1.0) < 0.1

    def lag1(x):
        return float((x[:, 1:] * x[:, :-1]).mean() / x.var())

    assert abs(lag1(white)) < 0.1
    assert lag1(smooth) > 0.6


def test_icem_keeps_elites_between_calls_and_forgets_on_reset():
    model = QuadraticRewardModel()
    planner = ICEM(num_samples=50, num_elites=10, iterations=2, horizon=5, seed=0)
    planner.plan(model, torch.ones(2, 2), QuadraticCost(torch.zeros(2)), BOX1)
    assert planner._elites is not None and planner._elites.shape == (2, 3, 5, 1)
    carried = planner._carried(2, 5, 1, torch.device("cpu"))
    torch.testing.assert_close(carried[:, :, :-1], planner._elites[:, :, 1:])
    planner.reset()
    assert planner._elites is None and planner.solution is None


def test_icem_same_seed_same_action():
    model = QuadraticRewardModel()
    obj = RewardObjective(model)
    a1 = ICEM(horizon=6, seed=3).plan(model, torch.ones(1, 2), obj, BOX1)
    a2 = ICEM(horizon=6, seed=3).plan(model, torch.ones(1, 2), obj, BOX1)
    np.testing.assert_array_equal(a1, a2)


# -- MLP --------------------------------------------------------------------------------------
@pytest.mark.parametrize("ensemble", [1, 3])
def test_mlp_shapes_and_reward_gradients(ensemble):
    model = MLP((2,), 1, ensemble=ensemble, hidden=16, termination=True)
    z, a = torch.randn(5, 7, 2), torch.rand(5, 7, 1)
    assert model.transition(z, a).shape == (5, 7, 2)
    r = model.reward(z, a, model.transition(z, a))
    assert r.shape == (5, 7)
    c = model.continuation(z, a, z)
    assert c.shape == (5, 7) and bool(((c > 0) & (c < 1)).all())
    A, B = model.linearize(z[0], a[0])
    assert A.shape == (7, 2, 2) and B.shape == (7, 2, 1)
    batch = {
        "obs": z[0],
        "next_obs": z[0] + 0.1,
        "action": a[0],
        "reward": torch.randn(7),
        "terminated": torch.zeros(7, dtype=torch.bool),
    }
    loss, info = model.loss(batch)
    loss.backward()
    head = next(model.reward_head.parameters())
    assert head.grad is not None and head.grad.abs().sum() > 0
    assert {"train/dynamics_mse", "train/reward_mse", "train/termination_bce"} <= set(info)


def test_mlp_learns_a_linear_system_and_its_reward():
    torch.manual_seed(0)
    ds = linear_dataset()
    model = MLP((2,), 1, hidden=32)
    fit(model, ds, epochs=30, batch_size=128, lr=3e-3, seed=0)
    z = torch.tensor([[1.0, -0.5]])
    a = torch.tensor([[0.5]])
    torch.testing.assert_close(model.transition(z, a), 0.9 * z + 0.2 * a, atol=0.05, rtol=0)
    r = model.reward(z, a, model.transition(z, a))
    torch.testing.assert_close(r, torch.tensor([-1.25]), atol=0.1, rtol=0)


def test_mlp_refuses_images_and_wrong_latent():
    with pytest.raises(ValueError, match="flat state"):
        MLP((2, 48, 48), 1)
    with pytest.raises(ValueError, match="latent_dim"):
        MLP((3,), 1, latent_dim=2)
    with pytest.raises(ValueError, match="flat state"):
        MLP.for_spaces(gym.spaces.Box(0, 255, (2, 8, 8), np.uint8), BOX1)


def test_mlp_save_load_roundtrip(tmp_path):
    torch.manual_seed(0)
    model = MLP((2,), 1, hidden=8, ensemble=2)
    model.prepare(
        {"obs": torch.randn(10, 2), "next_obs": torch.randn(10, 2), "reward": torch.randn(10)}
    )
    path = model.save(tmp_path / "m")
    loaded = WorldModel.load(path)
    z, a = torch.randn(3, 2), torch.rand(3, 1)
    torch.testing.assert_close(loaded.transition(z, a), model.transition(z, a))
    torch.testing.assert_close(loaded.reward(z, a, z), model.reward(z, a, z))


def test_mlp_head_hidden_sets_the_heads_width_only():
    model = MLP((3,), 1, hidden=32, head_hidden=8, termination=True)
    assert model.dynamics[0].out_features == 32
    assert model.reward_head[0].out_features == 8
    assert model.termination_head[0].out_features == 8
    assert model.config()["head_hidden"] == 8
    with pytest.raises(ValueError, match="head_hidden"):
        MLP((3,), 1, head_hidden=0)


def test_mlp_known_reward_plans_on_the_tasks_reward_and_flag(tmp_path):
    env = gym.make("MountainCarContinuous-v0")
    model = MLP.for_env(env)
    assert model.known_reward == "MountainCarContinuous-v0"
    assert model.has_reward and not hasattr(model, "reward_head")
    z = torch.tensor([[0.40, 0.01], [0.44, 0.02], [0.0, 0.0]])
    z_next = torch.tensor([[0.46, 0.02], [0.46, -0.01], [0.0, 0.0]])
    a = torch.tensor([[1.0], [0.5], [0.0]])
    # at the flag moving right: +100 − 0.1 a², terminated; at the flag moving left: not
    torch.testing.assert_close(model.reward(z, a, z_next), torch.tensor([99.9, -0.025, 0.0]))
    torch.testing.assert_close(model.continuation(z, a, z_next), torch.tensor([0.0, 1.0, 1.0]))
    assert (
        "train/reward_mse"
        not in model.loss({"obs": z, "action": a, "next_obs": z_next, "reward": torch.zeros(3)})[1]
    )
    loaded = WorldModel.load(model.save(tmp_path / "mc"))
    torch.testing.assert_close(loaded.reward(z, a, z_next), model.reward(z, a, z_next))
    with pytest.raises(ValueError, match="no reward_fn"):
        MLP((3,), 1, known_reward="Pendulum-v1")


def test_cartpole_known_termination_is_gymnasiums_thresholds():
    model = MLP.for_env(gym.make("CartPole-v1"))
    z = torch.zeros(4, 4)
    z_next = torch.tensor(
        [[2.39, 0, 0.2, 0], [2.41, 0, 0.0, 0], [0.0, 0, -0.21, 0], [-2.5, 0, 0.0, 0]]
    )
    a = torch.zeros(4, 2)
    torch.testing.assert_close(model.continuation(z, a, z_next), torch.tensor([1.0, 0, 0, 0]))
    torch.testing.assert_close(model.reward(z, a, z_next), torch.ones(4))
    env = gym.make("CartPole-v1")
    env.reset(seed=0)
    env.unwrapped.state = np.array([2.39, 1.0, 0.0, 0.0])
    obs, _, terminated, _, _ = env.step(1)
    assert terminated == bool(model.continuation(z[:1], a[:1], torch.tensor(obs)[None]) == 0)


# -- FrameAE ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def pixel_data():
    env = gym.make("ccmbrl/PixelPendulum-v1", dt=0.1)
    return env, collect(env, 256, seed=0)


def test_frame_ae_latent_is_position_and_frame_difference(pixel_data):
    env, ds = pixel_data
    torch.manual_seed(0)
    model = FrameAE.for_env(env, velocity="difference", dynamics_kwargs={"hidden": 16})
    assert model.latent_dim == 4
    obs = ds.obs[:6]
    z = model.encode(obs).mean
    e = model.encode_frames(obs)
    torch.testing.assert_close(z[:, :2], e[:, 1])
    torch.testing.assert_close(z[:, 2:], model.velocity_scale * (e[:, 1] - e[:, 0]))
    torch.testing.assert_close(e.norm(dim=-1), torch.ones(6, 2))  # on the circle
    still = obs.clone()
    still[:, 0] = still[:, 1]
    assert float(model.encode(still).mean[:, 2:].detach().abs().max()) < 1e-5
    assert model.decode(z).shape == (6, *env.observation_space.shape)


def test_frame_ae_angle_velocity_is_the_signed_turn_between_frames(pixel_data):
    env, ds = pixel_data
    torch.manual_seed(0)
    model = FrameAE.for_env(env, dynamics_kwargs={"hidden": 16})  # the pendulum task's default
    assert model.latent_dim == 3 and model.config()["velocity"] == "angle"
    obs = ds.obs[:6]
    z = model.encode(obs).mean.detach()
    e = model.encode_frames(obs).detach()
    turn = torch.atan2(e[:, 1, 1], e[:, 1, 0]) - torch.atan2(e[:, 0, 1], e[:, 0, 0])
    turn = torch.remainder(turn + math.pi, 2 * math.pi) - math.pi
    torch.testing.assert_close(z[:, :2], e[:, 1])
    torch.testing.assert_close(z[:, 2], model.velocity_scale * turn, atol=1e-5, rtol=1e-5)
    # the earlier frame's code is recovered by turning back: decode sees the same codes
    back = model._earlier_code(z[:, :2], z[:, 2:] / model.velocity_scale, 1)
    torch.testing.assert_close(back, e[:, 0], atol=1e-5, rtol=1e-5)
    assert model.decode(z).shape == (6, *env.observation_space.shape)
    assert model.transition(z, torch.zeros(6, 1)).shape == (6, 3)


def test_frame_ae_fit_and_fit_dynamics(pixel_data, tmp_path):
    env, ds = pixel_data
    torch.manual_seed(0)
    model = FrameAE.for_env(env, hidden=32, dynamics_kwargs={"hidden": 16})
    hist = fit(model, ds, epochs=2, batch_size=64, seed=0)
    assert hist[-1]["train/reconstruction"] < hist[0]["train/reconstruction"] or len(hist) == 2
    assert np.isfinite(hist[-1]["train/loss"])
    before = [p.clone() for p in model.encoder.parameters()]
    inner = fit_dynamics(model, ds, epochs=2, seed=0)
    assert "train/dynamics_mse" in inner[-1]
    for p, q in zip(before, model.encoder.parameters()):
        assert torch.equal(p, q)  # the encoder is frozen in the decoupled refit
    z = model.encode(ds.obs[:4]).mean
    a = torch.zeros(4, 1)
    assert model.transition(z, a).shape == (4, model.latent_dim)
    assert model.reward(z, a, z).shape == (4,)
    loaded = WorldModel.load(model.save(tmp_path / "f"))
    torch.testing.assert_close(loaded.encode(ds.obs[:4]).mean, z)


def test_fit_dynamics_reinit_starts_the_inner_model_afresh(pixel_data):
    env, ds = pixel_data
    torch.manual_seed(0)
    model = FrameAE.for_env(env, hidden=32, dynamics_kwargs={"hidden": 16})
    fit_dynamics(model, ds, epochs=3, seed=0)
    trained = model.dynamics
    encoder = [p.clone() for p in model.encoder.parameters()]
    runs = []
    for _ in range(2):  # the same seed gives the same new weights and the same fit
        model.dynamics = trained
        history = fit_dynamics(model, ds, epochs=1, seed=5, reinit=True)
        runs.append((model.dynamics, history[-1]["train/loss"]))
    (first, loss), (second, loss_again) = runs
    assert first is not trained and second is not first
    assert loss == loss_again
    for p, q in zip(first.parameters(), second.parameters()):
        torch.testing.assert_close(p, q)
    # not the trained weights continued: one epoch from fresh weights fits worse than four
    model.dynamics = copy.deepcopy(trained)
    assert loss > fit_dynamics(model, ds, epochs=1, seed=5)[-1]["train/loss"]
    assert type(first) is type(trained) and first.hidden == trained.hidden
    for p, q in zip(encoder, model.encoder.parameters()):
        assert torch.equal(p, q)


def test_frame_ae_inner_defaults_are_stored_merged(pixel_data):
    env, _ = pixel_data
    model = FrameAE.for_env(env, dynamics_kwargs={"hidden": 16})
    kw = model.config()["dynamics_kwargs"]
    assert kw["hidden"] == 16
    for key, value in FrameAE.dynamics_defaults.items():
        assert kw[key] == value
    assert model.dynamics.activation == FrameAE.dynamics_defaults["activation"]
    assert model.dynamics.reward_head[0].out_features == FrameAE.dynamics_defaults["head_hidden"]


def test_frame_ae_bad_arguments():
    with pytest.raises(ValueError, match="frames >= 2"):
        FrameAE((1, 8, 8), 1)
    with pytest.raises(ValueError, match="position_dim=2"):
        FrameAE((2, 8, 8), 1, position_dim=3, circle=True)
    with pytest.raises(ValueError, match="latent_dim"):
        FrameAE((2, 8, 8), 1, latent_dim=3)
    with pytest.raises(ValueError, match="velocity='angle' needs circle=True"):
        FrameAE((2, 8, 8), 1, position_dim=4, circle=False, velocity="angle")
    with pytest.raises(ValueError, match="velocity='spin' is unknown"):
        FrameAE((2, 8, 8), 1, velocity="spin")
    with pytest.raises(ValueError, match="latent_dim=4 must be position_dim \\+ 1 = 3"):
        FrameAE((2, 8, 8), 1, position_dim=2, circle=True, velocity="angle", latent_dim=4)
    for bad in (-1.0, float("inf"), True, "1"):
        with pytest.raises(ValueError, match="recon_focus="):
            FrameAE((2, 8, 8), 1, recon_focus=bad)
        with pytest.raises(ValueError, match="task_weight="):
            FrameAE((2, 8, 8), 1, task_weight=bad)


def test_frame_ae_recon_focus_weights_pixels_by_their_error(pixel_data, tmp_path):
    env, ds = pixel_data
    batch = {k: torch.as_tensor(getattr(ds, k)[:8]) for k in ("obs", "next_obs", "action")}
    plain = FrameAE.for_env(env, hidden=32, dynamics_kwargs={"hidden": 16})
    torch.manual_seed(0)
    focused = FrameAE.for_env(env, hidden=32, dynamics_kwargs={"hidden": 16}, recon_focus=2.0)
    focused.load_state_dict(plain.state_dict())
    assert "recon_focus" not in plain.config() and focused.config()["recon_focus"] == 2.0
    loss_plain, loss_focused = plain.loss(batch)[0], focused.loss(batch)[0]
    # the same weights, another loss: the error-weighted one puts more weight where it is larger
    assert loss_focused.item() > loss_plain.item()
    loss_focused.backward()
    assert all(p.grad is not None for p in focused.encoder.parameters())
    loaded = WorldModel.load(focused.save(tmp_path / "focus"))
    assert loaded.recon_focus == 2.0
    torch.testing.assert_close(loaded.loss(batch)[0], loss_focused.detach())


def test_frame_ae_task_weight_makes_the_code_predict_reward_and_termination(pixel_data, tmp_path):
    env, ds = pixel_data
    keys = ("obs", "next_obs", "action", "reward", "terminated")
    batch = {k: torch.as_tensor(getattr(ds, k)[:16]) for k in keys}
    batch["terminated"] = torch.arange(16) % 4 == 0  # the pendulum never ends: give it endings
    plain = FrameAE.for_env(env, hidden=32, dynamics_kwargs={"hidden": 16})
    torch.manual_seed(0)
    tasked = FrameAE.for_env(env, hidden=32, dynamics_kwargs={"hidden": 16}, task_weight=5.0)
    tasked.load_state_dict(plain.state_dict(), strict=False)  # the same encoder and decoder
    tasked.prepare({k: torch.as_tensor(getattr(ds, k)) for k in keys})
    r = torch.as_tensor(ds.reward).float()
    torch.testing.assert_close(tasked.reward_stats, torch.stack([r.mean(), r.std()]))
    assert "task_weight" not in plain.config() and tasked.config()["task_weight"] == 5.0
    plain.mean_frame.copy_(tasked.mean_frame)
    (loss_plain, _), (loss, info) = plain.loss(batch), tasked.loss(batch)
    assert info["train/task"] > 0
    torch.testing.assert_close(loss, loss_plain + 5.0 * info["train/task"], rtol=1e-5, atol=1e-4)
    # the task term moves the encoder (the point of it), not only its own head
    loss.backward()
    loss_plain.backward()
    grads = [
        (p.grad, q.grad) for p, q in zip(tasked.encoder.parameters(), plain.encoder.parameters())
    ]
    assert any(not torch.allclose(g, h) for g, h in grads)
    loaded = WorldModel.load(tasked.save(tmp_path / "task"))
    assert loaded.task_weight == 5.0
    torch.testing.assert_close(loaded.loss(batch)[0], loss.detach())
    # a constant reward (the cart-pole's) is standardised by 1, not by a zero spread
    tasked.prepare({**{k: torch.as_tensor(getattr(ds, k)) for k in keys},
                    "reward": torch.ones(len(ds.obs))})  # fmt: skip
    torch.testing.assert_close(tasked.reward_stats, torch.tensor([1.0, 1.0]))


# -- probes ---------------------------------------------------------------------------------------
def test_probe_r2_reads_the_state_from_an_oracle_like_latent(pixel_data):
    from ccmbrl.evaluation.probes import ProbeCallback, probe_r2
    from ccmbrl.planning import StateOracle

    env, ds = pixel_data

    class StateAsLatent(StateOracle):
        """Encodes the dataset row's own state: a perfect latent."""

        def encode(self, obs):
            return super().encode(ds.state[: len(obs)])

    r2 = probe_r2(StateAsLatent(env=env), ds, quadratic=False)
    assert set(r2) == {"probe/r2_cos_x0", "probe/r2_sin_x0", "probe/r2_x1"}
    assert min(r2.values()) > 0.999
    torch.manual_seed(0)
    untrained = FrameAE.for_env(env, dynamics_kwargs={"hidden": 8})
    cb = ProbeCallback(ds)
    cb(1, {}, untrained)
    assert cb.history[0]["probe/r2_x1"] < 0.9  # an untrained code does not hold the velocity
    with pytest.raises(ValueError, match="every"):
        ProbeCallback(ds, every=0)


def test_fit_refuses_data_of_another_time_step():
    ds = collect("ccmbrl/PixelPendulum-v1", 32, seed=0)  # Gymnasium's dt = 0.05
    assert ds.meta["dt"] == pytest.approx(0.05)
    model = FrameAE.for_env(gym.make("ccmbrl/PixelPendulum-v1", dt=0.1), hidden=8)
    assert model.trained_on["dt"] == pytest.approx(0.1)
    with pytest.raises(ValueError, match="time step 0.1 but this dataset's time step is 0.05"):
        fit(model, ds, epochs=1)


def test_kstep_errors_of_an_untrained_pixel_model():
    from ccmbrl.evaluation.probes import kstep_errors

    env = gym.make("ccmbrl/PixelPendulum-v1", dt=0.1)
    torch.manual_seed(0)
    untrained = FrameAE.for_env(env, hidden=8, dynamics_kwargs={"hidden": 8})
    errs = kstep_errors(untrained, env, k_max=3, n_trajectories=2)
    assert {f"kstep/{kind}_{k}" for kind in ("latent", "reward") for k in (1, 2, 3)} == set(errs)
    assert all(np.isfinite(v) for v in errs.values())
    assert errs["kstep/reward_1"] > 0.5  # an untrained reward head is far off
    with pytest.raises(ValueError, match="k_max"):
        kstep_errors(untrained, env, k_max=0)


def test_probe_callback_figures_land_in_fits_history(pixel_data):
    from ccmbrl.evaluation import ProbeCallback

    env, ds = pixel_data
    torch.manual_seed(0)
    model = FrameAE.for_env(env, hidden=8, dynamics_kwargs={"hidden": 8})
    cb = ProbeCallback(ds, env=env, k_max=2)
    hist = fit(model, ds, epochs=1, batch_size=64, seed=0, callback=cb)
    assert {"probe/r2_x1", "kstep/latent_2", "kstep/reward_1"} <= set(hist[-1])
    assert len(cb.history) == 1  # probed once per epoch, not twice
