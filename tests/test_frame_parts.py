"""FrameAE built from parts: each option one part, the saved format kept, the task's layout."""

import ast
import itertools
import math
import types
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from ccmbrl.models import MLP, FrameAE, WorldModel
from ccmbrl.models.frame_ae import frame_layout
from ccmbrl.models.frame_parts import (
    AngleVelocity,
    CirclePosition,
    ConfigurationPosition,
    ConfigurationVelocity,
    DifferenceVelocity,
    FlatPosition,
    FramePixels,
    GaussianBlur,
    Glimpse,
    SpatialSoftmaxEncoder,
)

SHAPE = (2, 16, 16)

#: The state-dict keys FrameAE wrote before it was built from parts (keypoint encoder, blur on):
#: a file with exactly these must still load.
LEGACY_KEYS = {
    "blur_taps", "mean_frame",
    "decoder.0.bias", "decoder.0.weight", "decoder.2.bias", "decoder.2.weight",
    "decoder.4.bias", "decoder.4.weight",
    "dynamics.delta_mean", "dynamics.delta_std", "dynamics.obs_mean", "dynamics.obs_std",
    "dynamics.reward_mean", "dynamics.reward_std",
    "dynamics.dynamics.0.bias", "dynamics.dynamics.0.weight", "dynamics.dynamics.2.bias",
    "dynamics.dynamics.2.weight", "dynamics.dynamics.4.bias", "dynamics.dynamics.4.weight",
    "dynamics.reward_head.0.bias", "dynamics.reward_head.0.weight",
    "dynamics.reward_head.2.bias", "dynamics.reward_head.2.weight",
    "dynamics.reward_head.4.bias", "dynamics.reward_head.4.weight",
    "encoder.conv.0.bias", "encoder.conv.0.weight", "encoder.conv.2.bias",
    "encoder.conv.2.weight", "encoder.grid", "encoder.head.bias", "encoder.head.weight",
    "encoder.log_temperature",
}  # fmt: skip

#: Today's per-env layouts (what Task.pixel_model_kwargs held) and each env's configuration.
BUILT_IN = {
    "Pendulum-v1": (("angle",), {"position_dim": 2, "circle": True, "velocity": "angle"}),
    "CartPole-v1": (("linear", "angle"), {"position_dim": 4, "circle": False}),
    "Acrobot-v1": (("angle", "angle"), {"position_dim": 4, "circle": False}),
    "MountainCar-v0": (("linear",), {"position_dim": 1, "circle": False}),
    "MountainCarContinuous-v0": (("linear",), {"position_dim": 1, "circle": False}),
}

OPTIONS = [
    dict(position_dim=p, circle=c, velocity=v, encoder=e, downsample=d, blur=b)
    for (p, c, v), e, (d, b) in itertools.product(
        [(4, False, "difference"), (1, False, "difference"), (2, True, "difference"),
         (2, True, "angle")],
        ["keypoints", "mlp"],
        [(2, 1.5), (1, 0.0)],
    )
]  # fmt: skip


def _obs(n=6, seed=0):
    return torch.randint(
        0, 256, (n, *SHAPE), dtype=torch.uint8, generator=torch.Generator().manual_seed(seed)
    )


def _tiny(seed=0, **options):
    torch.manual_seed(seed)
    model = FrameAE(SHAPE, 1, hidden=8, dynamics_kwargs={"hidden": 8}, **options)
    model.prepare({"obs": _obs(32, seed=1)})  # a mean frame that is not the 0.5 default
    return model.eval()


def _outputs(model):
    obs = _obs()
    z = model.encode(obs).mean
    a = torch.full((len(obs), 1), 0.3)
    zn = model.transition(z, a)
    return [z, model.decode(z), zn, model.reward(z, a, zn)]


def _assert_same(model, other):
    for x, y in zip(_outputs(model), _outputs(other)):
        assert torch.equal(x, y)


# -- the saved format -----------------------------------------------------------------------------
@pytest.mark.parametrize("options", OPTIONS, ids=lambda o: "-".join(map(str, o.values())))
def test_save_and_load_give_identical_outputs(options, tmp_path):
    model = _tiny(**options)
    loaded = WorldModel.load(model.save(tmp_path / "m"))
    assert loaded.config() == model.config()
    _assert_same(model, loaded)


def test_a_file_in_the_format_before_the_parts_still_loads(tmp_path, monkeypatch):
    model = _tiny(position_dim=2, circle=True, velocity="angle")
    # the taps as the old FrameAE computed and saved them
    radius = max(1, math.ceil(3 * model.blur))
    taps = torch.exp(-0.5 * (torch.arange(-radius, radius + 1) / model.blur) ** 2)
    legacy = {**model.state_dict(), "blur_taps": taps / taps.sum()}
    assert set(legacy) == LEGACY_KEYS
    monkeypatch.setattr(model, "state_dict", lambda: legacy)  # write exactly the old keys
    path = model.save(tmp_path / "old")
    monkeypatch.undo()
    loaded = WorldModel.load(path)
    torch.testing.assert_close(loaded.pixels.blur.taps, legacy["blur_taps"], rtol=0, atol=0)
    _assert_same(model, loaded)
    # the old keys load inside a larger module too (an agent's policy holds the model)
    holder = torch.nn.Module()
    holder.world_model = _tiny(seed=3, position_dim=2, circle=True, velocity="angle")
    holder.load_state_dict({f"world_model.{k}": v for k, v in legacy.items()})
    _assert_same(model, holder.world_model.eval())


def test_the_blur_taps_are_not_saved():
    assert "blur_taps" not in _tiny().state_dict()
    assert not any("taps" in key for key in _tiny().state_dict())


# -- options → parts ----------------------------------------------------------------------------
def test_each_option_selects_one_part():
    model = _tiny(position_dim=2, circle=True, velocity="angle", encoder="mlp", blur=0.0)
    assert isinstance(model.position_code, CirclePosition)
    assert isinstance(model.velocity_code, AngleVelocity) and model.latent_dim == 3
    assert isinstance(model.encoder, torch.nn.Sequential)  # the MLP encoder
    assert isinstance(model.pixels.blur, torch.nn.Identity)
    assert isinstance(model.dynamics, MLP)
    model = _tiny()  # the defaults: a flat 4-D code, its difference, keypoints, blur
    assert isinstance(model.position_code, FlatPosition)
    assert isinstance(model.velocity_code, DifferenceVelocity) and model.latent_dim == 8
    assert isinstance(model.encoder, SpatialSoftmaxEncoder)
    assert isinstance(model.pixels.blur, GaussianBlur)
    assert model.pixels.frame_shape == (8, 8)


@pytest.mark.parametrize("velocity", [DifferenceVelocity, AngleVelocity])
def test_a_velocity_coding_recovers_the_earlier_code(velocity):
    angles = torch.tensor([[0.3, 0.5], [2.9, -3.0], [-1.0, -1.2]])  # the last wraps past π
    e = torch.stack([angles.cos(), angles.sin()], -1)  # (3, 2 frames, 2)
    code = velocity(2, 4.0)
    z = code(e[:, 0], e[:, 1])
    assert z.shape == (3, 2 + code.size)
    e_now, vel = code.split(z)
    torch.testing.assert_close(e_now, e[:, 1])
    torch.testing.assert_close(code.earlier(e_now, vel, 1), e[:, 0], atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(code.earlier(e_now, vel, 0), e[:, 1])


def test_angle_velocity_is_the_signed_turn():
    e = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]])  # a quarter turn anticlockwise
    z = AngleVelocity(2, 2.0)(e[:, 0], e[:, 1])
    torch.testing.assert_close(z[0, 2], torch.tensor(2.0 * math.pi / 2))


def test_a_configuration_code_has_one_slot_and_one_velocity_per_coordinate():
    kinds = ("linear", "angle", "angle")
    position, velocity = ConfigurationPosition(kinds), ConfigurationVelocity(kinds, 4.0)
    assert position.dim == 5 and velocity.size == 3
    raw = torch.tensor([[0.7, 3.0, 4.0, 0.0, -2.0], [-0.1, 1.0, 0.0, 1.0, 1.0]])
    e_prev = position(raw)
    torch.testing.assert_close(e_prev[0], torch.tensor([0.7, 0.6, 0.8, 0.0, -1.0]))
    # move the cart by 0.2 and turn the two angle slots by +0.1 and −0.3 rad
    turn = lambda v, a: torch.stack(  # noqa: E731
        [v[..., 0] * math.cos(a) - v[..., 1] * math.sin(a),
         v[..., 0] * math.sin(a) + v[..., 1] * math.cos(a)], -1)  # fmt: skip
    e_now = torch.cat(
        [e_prev[:, :1] + 0.2, turn(e_prev[:, 1:3], 0.1), turn(e_prev[:, 3:], -0.3)], -1
    )
    z = velocity(e_prev, e_now)
    assert z.shape == (2, 8)
    torch.testing.assert_close(z[:, 5:] / 4.0, torch.tensor([[0.2, 0.1, -0.3]] * 2))
    e, v = velocity.split(z)
    torch.testing.assert_close(velocity.earlier(e, v, 1), e_prev, atol=1e-6, rtol=1e-6)


def test_frame_ae_with_a_configuration_saves_and_loads(tmp_path):
    model = _tiny(configuration=("linear", "angle"))
    assert (model.position_dim, model.latent_dim) == (3, 5)
    assert model.config()["configuration"] == ["linear", "angle"]
    loaded = WorldModel.load(model.save(tmp_path / "m"))
    _assert_same(model, loaded)
    z = model.encode(_obs()).mean
    torch.testing.assert_close(z[:, 1:3].norm(dim=-1), torch.ones(len(z)))


def test_a_callers_layout_replaces_the_tasks_layout_as_a_whole():
    env = gym.make("ccmbrl/PixelCartPole-v1")
    model = FrameAE.for_env(env, configuration=("linear", "angle"), hidden=8)
    assert model.position_dim == 3 and model.circle is False
    assert FrameAE.for_env(env, position_dim=2, hidden=8).position_dim == 2
    env.close()


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"configuration": ("linear", "spin")}, "'angle' or 'linear'"),
        ({"configuration": ()}, "'angle' or 'linear'"),
        ({"configuration": ("angle",), "circle": True}, "leave position_dim, circle and velocity"),
        ({"configuration": ("angle",), "position_dim": 4}, "position_dim 2"),
    ],
)
def test_configuration_errors_name_the_value_and_the_fix(kwargs, words):
    with pytest.raises(ValueError, match=words):
        FrameAE(SHAPE, 1, **kwargs)


def test_position_codes():
    e = torch.tensor([[3.0, 4.0], [0.0, -2.0]])
    torch.testing.assert_close(CirclePosition(2)(e), torch.tensor([[0.6, 0.8], [0.0, -1.0]]))
    assert FlatPosition(2)(e) is e


def test_frame_pixels_pool_blur_and_restore():
    pixels = FramePixels((16, 12), downsample=4, blur=1.0)
    frames = torch.full((3, 2, 16, 12), 255, dtype=torch.uint8)
    x = pixels(frames)
    assert x.shape == (3, 2, 12) and pixels.frame_shape == (4, 3)
    torch.testing.assert_close(x, torch.ones_like(x))  # a white frame stays white
    restored = pixels.restore(torch.rand(3, 2, 4, 3))
    assert restored.shape == (3, 2, 16, 12)
    plain = FramePixels((4, 4), downsample=1, blur=0.0)
    frames = torch.rand(5, 4, 4)
    torch.testing.assert_close(plain(frames), frames.flatten(-2), rtol=0, atol=0)


# -- errors -----------------------------------------------------------------------------------
def test_part_errors_name_the_value_and_the_fix():
    with pytest.raises(ValueError, match="encoder='conv' is unknown: use 'keypoints' or 'mlp'"):
        FrameAE(SHAPE, 1, encoder="conv")
    with pytest.raises(ValueError, match="downsample=3 must be a positive integer dividing"):
        FrameAE(SHAPE, 1, downsample=3)
    with pytest.raises(ValueError, match="blur=-1.0 must be >= 0"):
        FrameAE(SHAPE, 1, blur=-1.0)
    with pytest.raises(ValueError, match="velocity_scale=0.0 must be > 0"):
        FrameAE(SHAPE, 1, velocity_scale=0.0)
    with pytest.raises(ValueError, match="position_dim=0 must be a positive integer"):
        FrameAE(SHAPE, 1, position_dim=0)
    with pytest.raises(ValueError, match="sigma=0.0 must be > 0"):
        GaussianBlur(0.0)


def test_fit_dynamics_refuses_a_model_without_inner_dynamics():
    from ccmbrl.recipes import fit_dynamics

    with pytest.raises(TypeError, match="MLP is not a decoupled model"):
        fit_dynamics(MLP((3,), 1), None)

    class NoFreshDynamics(MLP):  # an inner model and codes, but no way to rebuild the inner one
        dynamics = MLP((3,), 1)

        def latent_transitions(self, data):
            return data

    with pytest.raises(TypeError, match=r"reinit=True\) needs NoFreshDynamics\.new_dynamics"):
        fit_dynamics(NoFreshDynamics((3,), 1), None, reinit=True)


def test_frame_ae_imports_neither_the_trainer_nor_the_tasks():
    root = Path(__file__).resolve().parents[1] / "ccmbrl" / "models"
    for name in ("frame_ae.py", "frame_parts.py"):
        tree = ast.parse((root / name).read_text(encoding="utf-8"))
        imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        assert not {m for m in imported if m and m.startswith(("ccmbrl.training", "ccmbrl.tasks"))}


# -- the task's layout ----------------------------------------------------------------------------
def test_frame_layout_follows_the_configuration():
    assert frame_layout(("angle",)) == {"position_dim": 2, "circle": True, "velocity": "angle"}
    assert frame_layout(("linear",)) == {"position_dim": 1, "circle": False}
    for flat in [(), ("linear", "angle"), ("angle", "angle"), ("linear", "linear")]:
        assert frame_layout(flat) == {"position_dim": 4, "circle": False}
    with pytest.raises(ValueError, match="configuration=\\('angular',\\) holds 'angular'"):
        frame_layout(("angular",))


@pytest.mark.parametrize("base_id", sorted(BUILT_IN))
def test_task_defaults_of_each_built_in_env_are_todays(base_id):
    from ccmbrl.tasks import TASKS

    configuration, layout = BUILT_IN[base_id]
    task = TASKS[base_id]
    memory = {"previous_action": True} if base_id == "CartPole-v1" else {}  # explicit Euler
    expected = {**layout, **memory, "dynamics_kwargs": {"termination": bool(task.terminates)}}
    assert FrameAE.task_defaults(task) == expected  # before and after Task.configuration lands
    from_configuration = types.SimpleNamespace(
        configuration=configuration,
        pixel_model_kwargs={},
        terminates=task.terminates,
        action_lag=int(bool(memory)),
    )
    assert FrameAE.task_defaults(from_configuration) == expected
    if getattr(task, "configuration", ()):
        assert tuple(task.configuration) == configuration


def test_a_tasks_own_pixel_model_kwargs_win_over_its_configuration():
    chosen = {"position_dim": 3, "circle": False}
    task = types.SimpleNamespace(
        configuration=("angle",), pixel_model_kwargs=chosen, terminates=False
    )
    assert FrameAE.task_defaults(task) == {**chosen, "dynamics_kwargs": {"termination": False}}
    unknown = types.SimpleNamespace(terminates=True)  # a task from before either field
    assert FrameAE.task_defaults(unknown)["position_dim"] == 4
    assert FrameAE.task_defaults(None) == {}


def test_for_env_builds_the_pendulum_on_the_circle():
    import ccmbrl  # noqa: F401  (registers the env ids)

    env = gym.make("ccmbrl/PixelPendulum-v1")
    model = FrameAE.for_env(env, hidden=8, dynamics_kwargs={"hidden": 8})
    assert isinstance(model.velocity_code, AngleVelocity) and model.latent_dim == 3
    z = model.encode(np.zeros((1, *env.observation_space.shape), np.uint8)).mean
    torch.testing.assert_close(z[0, :2].norm(), torch.tensor(1.0))


# -- the velocity window --------------------------------------------------------------------------
SHAPE5 = (5, *SHAPE[1:])


def _obs5(n=6, seed=0):
    return torch.randint(
        0, 256, (n, *SHAPE5), dtype=torch.uint8, generator=torch.Generator().manual_seed(seed)
    )


@pytest.mark.parametrize("window", [3, 4, 5])
@pytest.mark.parametrize("layout", [{}, {"position_dim": 2, "circle": True, "velocity": "angle"}])
def test_the_velocity_window_is_the_least_squares_slope_of_its_codes(window, layout):
    torch.manual_seed(0)
    model = FrameAE(SHAPE5, 1, hidden=8, velocity_frames=window, **layout)
    rng = np.random.default_rng(window)
    t = np.arange(window, dtype=np.float64)
    if layout:  # angles on the circle: the slope of the unwrapped angle
        angles = rng.normal(0.0, 0.3, window).cumsum()
        e = torch.tensor(np.stack([np.cos(angles), np.sin(angles)], -1), dtype=torch.float32)
        want = np.polyfit(t, angles, 1)[0]
        got = model.window_latent(e)[-1] / model.velocity_scale
    else:
        codes = rng.normal(size=(window, 4))
        e = torch.tensor(codes, dtype=torch.float32)
        want = np.polyfit(t, codes, 1)[0]
        got = model.window_latent(e)[4:] / model.velocity_scale
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(model.window_latent(e)[: model.position_dim], e[-1])


def test_a_window_of_two_frames_is_the_frame_difference_of_the_last_two():
    torch.manual_seed(0)
    five = FrameAE(SHAPE5, 1, hidden=8, velocity_frames=2)
    two = FrameAE((2, *SHAPE[1:]), 1, hidden=8)
    two.load_state_dict(five.state_dict())
    obs = _obs5()
    assert five.config()["velocity_frames"] == 2 == two.velocity_frames
    torch.testing.assert_close(five.encode(obs).mean, two.encode(obs[:, -2:]).mean)


def test_the_window_is_every_frame_the_env_stacks_and_an_old_file_keeps_two(tmp_path):
    torch.manual_seed(0)
    model = FrameAE(SHAPE5, 1, hidden=8, dynamics_kwargs={"hidden": 8})
    assert model.velocity_frames == 5 and model.config()["velocity_frames"] == 5
    env = gym.make("ccmbrl/PixelMountainCarContinuous-v0")  # an env that stacks five
    assert FrameAE.for_env(env, hidden=8).velocity_frames == env.observation_space.shape[0] == 5
    env.close()
    # a file written before the window existed has no velocity_frames: it read the last two
    old = {k: v for k, v in model.config().items() if k != "velocity_frames"}
    assert FrameAE.from_config(old).velocity_frames == 2
    path = model.save(tmp_path / "m")
    loaded = WorldModel.load(path)
    assert loaded.velocity_frames == 5
    torch.testing.assert_close(loaded.encode(_obs5()).mean, model.encode(_obs5()).mean)


@pytest.mark.parametrize("focus", [0.0, 1.0])
def test_a_velocity_window_trains_saves_and_loads(tmp_path, focus):
    torch.manual_seed(0)
    model = FrameAE(
        SHAPE5, 1, hidden=8, dynamics_kwargs={"hidden": 8}, velocity_frames=4, recon_focus=focus
    )
    obs = _obs5(8)
    batch = {"obs": obs, "next_obs": torch.roll(obs, 1, 0), "action": torch.zeros(8, 1)}
    loss, info = model.loss(batch)
    loss.backward()
    assert loss.shape == () and info["_z"].shape == (8, model.latent_dim) and torch.isfinite(loss)
    # the window's oldest frame (obs[:, 1]) is in the loss, the frame before it is not
    for frame, moves in ((0, False), (1, True)):
        other = obs.clone()
        other[:, frame] = 255 - other[:, frame]
        changed = model.loss({**batch, "obs": other})[0].item() != loss.item()
        assert changed is moves
    codes = model.latent_transitions({**batch, "reward": torch.zeros(8)})
    torch.testing.assert_close(codes["obs"], model.encode(obs).mean.detach())
    loaded = WorldModel.load(model.save(tmp_path / "m"))
    assert loaded.config()["velocity_frames"] == 4
    torch.testing.assert_close(loaded.encode(obs).mean, model.encode(obs).mean)


@pytest.mark.parametrize("window", [1, 6, True, 2.5])
def test_a_velocity_window_beyond_the_frames_is_refused(window):
    with pytest.raises(ValueError, match=r"velocity_frames=.* from 2 to the observation's 5"):
        FrameAE(SHAPE5, 1, velocity_frames=window)


# -- the glimpse ----------------------------------------------------------------------------------
def _square_frames(centres, size=16, half=1):
    """White frames with a black (2·half+1)² square at each integer ``(x, y)`` centre."""
    frames = torch.ones(len(centres), size, size)
    for i, (x, y) in enumerate(centres):
        frames[i, y - half : y + half + 1, x - half : x + half + 1] = 0.0
    return frames


def test_a_glimpse_centres_on_the_object_that_stands_out_and_follows_it():
    part = Glimpse((32, 32), blur=0.0)
    centres = [(9, 10), (16, 16), (22, 12), (12, 21)]
    frames = _square_frames(centres, size=32)
    part.mean_frame.copy_(frames.mean(0))  # each square's faint ghost pulls a little
    found = part.centres(frames)
    torch.testing.assert_close(found, torch.tensor(centres).float(), atol=0.5, rtol=0)
    part.mean_frame.fill_(1.0)  # against the plain background: on the square
    torch.testing.assert_close(
        part.centres(frames), torch.tensor(centres).float(), atol=0.05, rtol=0
    )
    # the crop moves with the object: every crop holds the square at its own centre
    crops = part(frames).reshape(len(centres), 16, 16)
    assert part.crop_shape == (16, 16) and part.pixels == 256
    torch.testing.assert_close(crops, crops[:1].expand_as(crops), atol=0.1, rtol=0)
    assert crops[0, 7:9, 7:9].max() < 0.2 and crops[0, 0, 0] > 0.9  # dark centre, white corner
    # uint8 frames give the same crops
    torch.testing.assert_close(part((frames * 255).to(torch.uint8)), part(frames))


def test_a_glimpse_shows_a_part_that_moves_relative_to_the_object():
    part = Glimpse((32, 32), blur=0.0)
    frames = _square_frames([(12, 16), (20, 16)], size=32)
    frames[0, 12:14, 14:16] = frames[1, 12:14, 17:19] = 0.5  # a "pole tip": right, then left
    part.mean_frame.fill_(1.0)  # the background (two frames' mean would hold both squares)
    crops = part(frames).reshape(2, 16, 16)
    # the square lies at the same place in both crops; the tip does not
    assert crops[:, 7:9, 7:9].max() < 0.2  # the square at the centre of both
    assert (crops[0] - crops[1]).abs().max() > 0.25


def test_frame_ae_with_a_glimpse_codes_trains_saves_and_loads(tmp_path):
    model = _tiny(glimpse=2)
    plain = _tiny()
    assert model.latent_dim == 2 * (4 + 2) and plain.latent_dim == 8
    assert isinstance(model.glimpse_part, Glimpse) and not hasattr(plain, "glimpse_part")
    assert model.config()["glimpse"] == 2 and "glimpse" not in plain.config()
    obs = _obs(8)
    model.train()
    batch = {"obs": obs, "next_obs": torch.roll(obs, 1, 0), "action": torch.zeros(8, 1)}
    loss, info = model.loss(batch)
    assert info["train/glimpse"] > 0
    torch.testing.assert_close(
        loss.detach(), torch.tensor(info["train/reconstruction"] + info["train/glimpse"])
    )
    loss.backward()
    assert all(p.grad is not None for p in model.glimpse_encoder.parameters())
    assert all(p.grad is not None for p in model.glimpse_decoder.parameters())
    # prepare set the glimpse's means from the data (not the 0.5 they start at)
    assert not torch.allclose(model.glimpse_mean, torch.full_like(model.glimpse_mean, 0.5))
    model.eval()
    loaded = WorldModel.load(model.save(tmp_path / "g"))
    assert loaded.glimpse == 2
    _assert_same(model, loaded)
    # the glimpse's entries change with the crop's content, the frame code's do not
    e = model.encode_frames(obs[:, -1])
    assert e.shape == (8, 6)


@pytest.mark.parametrize(
    "kwargs, words",
    [
        (dict(glimpse=-1), "glimpse=-1 must be a whole number"),
        (dict(glimpse=True), "glimpse=True must be a whole number"),
        (dict(glimpse=2, position_dim=2, circle=True), "leave circle and configuration unset"),
        (dict(glimpse=2, configuration=("linear", "angle")), "leave circle and configuration"),
    ],
)
def test_glimpse_errors_name_the_value_and_the_fix(kwargs, words):
    with pytest.raises(ValueError, match=words):
        FrameAE(SHAPE, 1, **kwargs)


def test_a_glimpse_refuses_odd_frames():
    with pytest.raises(
        ValueError, match=r"even frame sides of at least 8 pixels \(got \(15, 16\)\)"
    ):
        Glimpse((15, 16))
    with pytest.raises(ValueError, match="blur=-1.0 must be >= 0"):
        Glimpse((16, 16), blur=-1.0)
