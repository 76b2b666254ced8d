"""The records of the five built-in envs; importing ``ccmbrl.envs`` registers them.

Each env's facts are written here once: its pixel version, renderer and state box, its task
(goal, angles, time step, horizon, termination), the true-dynamics oracle's constants and its
default evaluation protocol. Why each horizon is what it is: docs/planners.md.

The reward and termination functions run on torch tensors (the state models plan on them) but are
written with tensor methods only, so this package needs no torch.
"""

from __future__ import annotations

import math
from typing import Any

from ccmbrl.envs.record import EnvRecord
from ccmbrl.envs.registration import _register_record
from ccmbrl.envs.renderers import (
    AcrobotRenderer,
    CartPoleRenderer,
    MountainCarRenderer,
    PendulumRenderer,
)
from ccmbrl.envs.samplers import box_sampler

PI = math.pi

PENDULUM = EnvRecord(
    "Pendulum-v1",
    goal_state=(0.0, 0.0),  # upright at rest
    angle_indices=(0,),
    goal_angle_index=0,
    dt_attribute="dt",
    default_dt=0.05,
    lookahead_s=2.0,
    # (cos θ, sin θ, θ̇): velocity weighted 0.1 as in Pendulum-v1's reward; with unit weights
    # the planner does not pump energy and never swings up
    oracle_weights=(1.0, 1.0, 0.1),
    strip_start=(PI - PI / 4, 0.0),  # π/4 from the bottom, at rest
    configuration=("angle",),
    pixel_id="ccmbrl/PixelPendulum-v1",
    image_size=(48, 48),
    renderer=PendulumRenderer(),
    # θ over the whole circle, θ̇ up to the env's speed limit
    state_sampler=box_sampler([-PI, -8.0], [PI, 8.0]),
    oracle_family="Pendulum",
    physics={"g": 10.0, "m": 1.0, "l": 1.0, "max_speed": 8.0, "max_torque": 2.0},
    protocol="pendulum-swingup",
)

# Gymnasium's CartPole-v1 thresholds: the cart leaves ±2.4 or the pole passes ±12°
_CARTPOLE_LIMITS = (2.4, None, 12 * 2 * PI / 360, None)


def _cartpole_fallen(obs: Any, action: Any, next_obs: Any) -> Any:
    return CARTPOLE.beyond_limits(next_obs)


def _cartpole_reward(obs: Any, action: Any, next_obs: Any) -> Any:
    return next_obs.new_ones(next_obs.shape[:-1])


_CARTPOLE_PHYSICS = {
    "gravity": 9.8,
    "masscart": 1.0,
    "masspole": 0.1,
    "length": 0.5,
    "force_mag": 10.0,
    "kinematics_integrator": "euler",
}

CARTPOLE = EnvRecord(
    "CartPole-v1",
    goal_state=(0.0, 0.0, 0.0, 0.0),  # centred, upright
    angle_indices=(2,),
    goal_angle_index=2,
    dt_attribute="tau",
    default_dt=0.02,
    # a shorter look-ahead lets even the true dynamics run the cart off the track
    lookahead_s=1.0,
    oracle_weights=(0.1, 0.1, 1.0, 0.1),  # (x, ẋ, θ, θ̇)
    strip_start=(0.0, 0.0, PI / 10, 0.0),  # pole π/10 from the top
    terminates=True,
    # known, because exploration seldom reaches the track's end: a learned termination head
    # knows the pole's ±12° but not the cart's ±2.4, and every failed episode of the learned
    # agent ended there
    reward_fn=_cartpole_reward,
    termination_fn=_cartpole_fallen,
    configuration=("linear", "angle"),
    limits=_CARTPOLE_LIMITS,
    pixel_id="ccmbrl/PixelCartPole-v1",
    image_size=(80, 80),
    # two frames, although the pole's tip moves a fraction of a pixel per frame: five (the
    # velocity as a slope) did not lift control above random pushes and doubled the training
    # (docs/why-control.md §8)
    renderer=CartPoleRenderer(),
    # inside the termination limits, with the speeds a random policy reaches
    state_sampler=box_sampler([-2.4, -2.0, -0.2095, -2.5], [2.4, 2.0, 0.2095, 2.5]),
    oracle_family="CartPole",
    physics=_CARTPOLE_PHYSICS,
    protocol="cartpole",
    # explicit Euler moves x and θ with the old velocities: a push first shows in the frame
    # after next, so one-step pixel transitions carry nothing of it (docs/why-control.md §8)
    action_lag=int(_CARTPOLE_PHYSICS["kinematics_integrator"] == "euler"),
)

# MountainCarContinuous-v0's flag: the episode ends there, moving right
_FLAG = 0.45


def _mountain_car_flag(obs: Any, action: Any, next_obs: Any) -> Any:
    return (next_obs[..., 0] >= _FLAG) & (next_obs[..., 1] >= 0.0)


def _mountain_car_reward(obs: Any, action: Any, next_obs: Any) -> Any:
    # +100 at the flag, −0.1 a² per step (the env's action space is already [-1, 1])
    flag = _mountain_car_flag(obs, action, next_obs).to(next_obs.dtype)
    return 100.0 * flag - 0.1 * action.to(next_obs.dtype).pow(2).sum(-1)


# both mountain cars sample their full observation box
_CAR_BOX = box_sampler([-1.2, -0.07], [0.6, 0.07])

MOUNTAIN_CAR_CONTINUOUS = EnvRecord(
    "MountainCarContinuous-v0",
    goal_state=(_FLAG, 0.0),
    default_dt=None,
    # a plan must reach from rest in the valley to the flag to see the reward at all
    horizon=80,
    terminates=True,
    reward_fn=_mountain_car_reward,
    termination_fn=_mountain_car_flag,
    configuration=("linear",),
    pixel_id="ccmbrl/PixelMountainCarContinuous-v0",
    image_size=(64, 64),
    frames=5,  # pooled, the car moves at most a pixel or two per step, far less near rest
    renderer=MountainCarRenderer(goal_position=_FLAG),
    state_sampler=_CAR_BOX,
)

MOUNTAIN_CAR = EnvRecord(
    "MountainCar-v0",
    goal_state=(0.5, 0.0),  # its flag, at rest
    horizon=30,
    terminates=True,
    configuration=("linear",),
    pixel_id="ccmbrl/PixelMountainCar-v0",
    image_size=(64, 64),
    frames=5,  # the same car and frames as MountainCarContinuous-v0
    renderer=MountainCarRenderer(goal_position=0.5),
    state_sampler=_CAR_BOX,
)

ACROBOT = EnvRecord(
    "Acrobot-v1",
    goal_state=(PI, 0.0, 0.0, 0.0),  # swung up
    angle_indices=(0, 1),
    goal_angle_index=0,
    dt_attribute="dt",
    default_dt=0.2,
    lookahead_s=4.0,
    terminates=True,
    configuration=("angle", "angle"),
    pixel_id="ccmbrl/PixelAcrobot-v1",
    image_size=(64, 64),
    renderer=AcrobotRenderer(),
    # half its observation box's speeds (|θ̇1| ≤ 4π, |θ̇2| ≤ 9π there): at dt 0.2 s a link at
    # 9π rad/s turns 5.7 rad between two frames, past the π a frame pair can resolve, and the
    # full box spends most of the data on speeds the swing-up never reaches (why-control §7)
    state_sampler=box_sampler([-PI, -PI, -2 * PI, -4 * PI], [PI, PI, 2 * PI, 4 * PI]),
)

#: The built-in records, in the order their pixel ids are registered.
BUILTIN_RECORDS = (PENDULUM, CARTPOLE, ACROBOT, MOUNTAIN_CAR, MOUNTAIN_CAR_CONTINUOUS)

for _record in BUILTIN_RECORDS:
    _register_record(_record, builtin=True)
