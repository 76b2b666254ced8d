"""Issue 11, bad input: every value that used to be accepted silently now raises a clear error
naming the value and the fix."""

from __future__ import annotations

import math
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import tiny_dataset

import ccmbrl  # noqa: F401
from ccmbrl import cli
from ccmbrl.agents import MPCAgent
from ccmbrl.data import TransitionDataset
from ccmbrl.envs import PixelObservation, register_pixel_env
from ccmbrl.losses import ControllabilityLoss
from ccmbrl.models import E2C
from ccmbrl.training import NonFiniteLossError, fit

SHAPE = (2, 16, 16)
BOX = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)
SMALL_CEM = dict(num_samples=8, num_elites=2, iterations=1)
PENDULUM = "ccmbrl/PixelPendulum-v1"


def _tiny(n=16, action_space=BOX, env_id=None, meta=None, seed=0) -> TransitionDataset:
    return tiny_dataset(n, action_space=action_space, seed=seed, env_id=env_id, meta=meta)


# -- fit -------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(max_grad_norm=-1), "max_grad_norm=-1 must be a finite number > 0"),
        (dict(max_grad_norm=0), "max_grad_norm=0 must be"),
        (dict(max_grad_norm=math.inf), "max_grad_norm=inf"),
        (dict(lr=math.inf), "lr=inf must be a finite number > 0"),
        (dict(epochs=1.9), "epochs=1.9 must be a whole number"),
        (dict(epochs=True), "epochs=True"),
        (dict(batch_size=8.5), "batch_size=8.5"),
    ],
)
def test_fit_refuses_bad_hyperparameters(kwargs, match):
    model = E2C(SHAPE, 1)
    before = [p.detach().clone() for p in model.parameters()]
    with pytest.raises(ValueError, match=match):
        fit(model, _tiny(), **{"epochs": 1, **kwargs})
    assert all(torch.equal(a, b) for a, b in zip(before, model.parameters()))  # untouched


def test_non_finite_parameters_after_a_step_are_caught_and_undone():
    """A finite loss and gradient can still step a parameter to inf: the step is undone."""
    torch.manual_seed(0)
    model = E2C(SHAPE, 1)
    model.register_parameter("edge", torch.nn.Parameter(torch.tensor([3.4e38])))  # float32 max

    def push(m, batch, z):  # a finite gradient on `edge`: Adam steps it by +lr = +1e37 -> inf
        return -m.edge.sum(), {}

    with pytest.raises(
        NonFiniteLossError, match="parameters became NaN or inf at epoch 1, update 1"
    ):
        fit(model, _tiny(), plugins=[push], epochs=1, batch_size=8, lr=1e37)
    assert all(torch.isfinite(p).all() for p in model.parameters())
    assert model.edge.item() == pytest.approx(3.4e38)


def test_fit_refuses_data_of_another_env_than_the_model_was_trained_on(tmp_path):
    discrete = gym.spaces.Discrete(3)
    acrobot = _tiny(action_space=discrete, env_id="ccmbrl/PixelAcrobot-v1")
    car = _tiny(action_space=discrete, env_id="ccmbrl/PixelMountainCar-v0")
    model = E2C(SHAPE, 3)
    fit(model, acrobot, epochs=1, checkpoint=tmp_path / "acrobot.pt")
    assert model.trained_on["base_env_id"] == "Acrobot-v1"
    with pytest.raises(ValueError, match="trained on data of env 'Acrobot-v1'.*'MountainCar-v0'"):
        fit(model, car, epochs=1)
    with pytest.raises(ValueError, match="'Acrobot-v1'.*'MountainCar-v0'"):
        fit(E2C(SHAPE, 3), car, epochs=1, init_from=tmp_path / "acrobot.pt")
    # same env id through the base id of a collected dataset: accepted
    fit(model, _tiny(action_space=discrete, meta={"base_env_id": "Acrobot-v1"}), epochs=1)
    # on purpose, across envs
    model.trained_on = None
    fit(model, car, epochs=1)
    # a Box action space of other bounds is another env too
    box_model = E2C(SHAPE, 1)
    fit(box_model, _tiny(), epochs=1)
    with pytest.raises(ValueError, match="action space"):
        fit(box_model, _tiny(action_space=gym.spaces.Box(-1.0, 1.0, (1,), np.float32)), epochs=1)


# -- models ----------------------------------------------------------------------------------------
def test_float_image_observations_must_lie_in_0_1():
    model = E2C(SHAPE, 1)
    with pytest.raises(ValueError, match=r"must lie in \[0, 1\], got values in \[255, 255\]"):
        model.encode(torch.full((1, *SHAPE), 255.0))
    with pytest.raises(ValueError, match=r"\[-5"):
        model.encode(torch.full((1, *SHAPE), -5.0))
    model.encode(torch.full((1, *SHAPE), 0.5))  # in range: fine


# -- envs ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("size", [(2.5, 48), "48", (True, 48), (48.0, 48)])
def test_pixel_sizes_must_be_two_integers(size):
    with pytest.raises(ValueError, match="size="):
        PixelObservation(gym.make("Pendulum-v1"), size=size, renderer="Pendulum-v1")
    with pytest.raises(ValueError, match="size="):
        register_pixel_env("test/BadSize-v0", "Pendulum-v1", size=size, renderer="Pendulum-v1")


def test_renderer_output_out_of_range_is_refused():
    def bright(state, size):
        return np.full(size, 300.0)

    env = PixelObservation(gym.make("Pendulum-v1"), size=(8, 8), renderer=bright)
    with pytest.raises(
        ValueError, match=r"renderer .*bright.* returned values in \[300.0, 300.0\]"
    ):
        env.reset(seed=0)

    def floats(state, size):
        return np.full(size, 200.4)

    ok = PixelObservation(gym.make("Pendulum-v1"), size=(8, 8), renderer=floats)
    obs, _ = ok.reset(seed=0)
    assert obs.dtype == np.uint8 and (obs == 200).all()

    def wrong_shape(state, size):
        return np.zeros((4, 4), np.uint8)

    bad = PixelObservation(gym.make("Pendulum-v1"), size=(8, 8), renderer=wrong_shape)
    with pytest.raises(ValueError, match=r"shape \(4, 4\) for size \(8, 8\)"):
        bad.reset(seed=0)


def test_nan_action_is_refused_before_it_poisons_the_env():
    env = gym.make("ccmbrl/PixelPendulum-v1")
    env.reset(seed=0)
    state = env.unwrapped.state.copy()
    with pytest.raises(ValueError, match="contains NaN or inf"):
        env.step(np.array([np.nan], np.float32))
    np.testing.assert_array_equal(env.unwrapped.state, state)
    _, _, _, _, info = env.step(np.array([0.5], np.float32))
    assert np.isfinite(info["state"]).all()


# -- losses ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(beta=math.inf), "beta=inf must be a finite number >= 0"),
        (dict(beta="auto", target=math.nan), "target=nan must be a finite"),
        (dict(beta="auto", target=0.0, beta_max=math.inf), "beta_max=inf"),
        (dict(eps=math.inf), "eps=inf"),
    ],
)
def test_controllability_loss_refuses_non_finite_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ControllabilityLoss(**kwargs)


# -- the agent -------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(goal_state=[np.nan, 0.0]), r"goal_state=\[nan, 0.0\] must be a 1-D array of finite"),
        (dict(goal_state=[[0.0, 0.0]]), "goal_state"),
        (dict(horizon=True), "horizon=True must be a positive whole number"),
    ],
)
def test_agent_refuses_bad_goal_state_and_horizon(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MPCAgent("E2C", "ccmbrl/PixelPendulum-v1", planner_kwargs=SMALL_CEM, device="cpu", **kwargs)


def test_agent_refuses_an_env_of_another_base_env_with_the_same_spaces(tmp_path):
    acrobot = gym.make("ccmbrl/PixelAcrobot-v1", max_episode_steps=8)
    car = gym.make("ccmbrl/PixelMountainCar-v0", max_episode_steps=8, frames=2)
    assert acrobot.observation_space == car.observation_space
    assert acrobot.action_space == car.action_space
    agent = MPCAgent(
        "E2C",
        acrobot,
        goal_state=np.zeros(4),
        horizon=2,
        planner_kwargs=SMALL_CEM,
        seed=0,
        device="cpu",
    )
    with pytest.raises(ValueError, match="set_env to this env: the agent was trained on 'Acrobot"):
        agent.set_env(car)
    agent.set_env(gym.make("ccmbrl/PixelAcrobot-v1"))  # the same base env: fine
    agent.save(tmp_path / "acrobot.zip")
    with pytest.raises(ValueError, match="onto this env: the agent was trained on 'Acrobot-v1'"):
        MPCAgent.load(tmp_path / "acrobot.zip", env=car)
    loaded = MPCAgent.load(tmp_path / "acrobot.zip", env=acrobot)
    assert loaded.base_env_id == "Acrobot-v1"


# -- the command line ------------------------------------------------------------------------------
class Foreign:
    """Any Python object: a torch file holding one needs unpickling."""


def _run(capsys, *argv):
    try:
        code = cli.main([str(a) for a in argv])
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--horizon", "0", "--starts", "1", "--steps", "2"], "--horizon 0 must be at least 1"),
        (["--steps", "0", "--starts", "1", "--horizon", "2"], "--steps 0 must be at least 1"),
        (["--starts", "0", "--steps", "2", "--horizon", "2"], "--starts 0 must be at least 1"),
    ],
)
def test_cli_refuses_zero_counts(capsys, flags, message):
    code, _, err = _run(
        capsys, "evaluate", "--env", "ccmbrl/PixelPendulum-v1", "--model", "oracle", *flags, "-q"
    )
    assert code == 2 and message in err


def test_cli_corrupt_or_foreign_model_files_give_one_line(capsys, tmp_path):
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"\x80\x02 this is not a model")
    code, _, err = _run(capsys, "evaluate", "--env", PENDULUM, "--model", corrupt, "--steps", "2")
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert f"--model '{corrupt}'" in err and "not a readable world-model file" in err

    foreign = tmp_path / "foreign.pt"
    torch.save({"model": Foreign()}, foreign)
    code, _, err = _run(
        capsys, "train", "--env", PENDULUM, "--init-from", foreign, "--n", "32",
        "--epochs", "1", "--out", tmp_path / "m.pt", "-q",
    )  # fmt: skip
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert f"--init-from '{foreign}'" in err and "weights_only=False" not in err
    agent_like = tmp_path / "agent.zip"
    with zipfile.ZipFile(agent_like, "w") as z:
        z.writestr("data", "{}")
        z.writestr("policy.pth", b"")
    code, _, err = _run(
        capsys, "evaluate", "--env", PENDULUM, "--model", agent_like, "--steps", "2"
    )
    assert code == 2 and "agent zip" in err
