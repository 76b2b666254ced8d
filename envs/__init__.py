"""ccmbrl.envs: pixel-observation wrappers, fast renderers, state samplers and registration.

Importing this package (``import ccmbrl`` does) registers ``ccmbrl/PixelPendulum-v1``,
``ccmbrl/PixelCartPole-v1``, ``ccmbrl/PixelAcrobot-v1``, ``ccmbrl/PixelMountainCar-v0`` and
``ccmbrl/PixelMountainCarContinuous-v0``.
"""

from ccmbrl.envs.registration import (
    BUILTIN_PIXEL_ENVS,
    make_pixel_env,
    register_pixel_env,
)
from ccmbrl.envs.renderers import (
    RENDERERS,
    AcrobotRenderer,
    CartPoleRenderer,
    MountainCarRenderer,
    PendulumRenderer,
    Renderer,
    get_renderer,
    render_states,
)
from ccmbrl.envs.samplers import box_sampler, get_state_sampler, register_state_sampler
from ccmbrl.envs.wrappers import PixelObservation, base_env_id, find_pixel_wrapper, reset_to_state

__all__ = [
    "BUILTIN_PIXEL_ENVS",
    "RENDERERS",
    "AcrobotRenderer",
    "CartPoleRenderer",
    "MountainCarRenderer",
    "PendulumRenderer",
    "PixelObservation",
    "Renderer",
    "base_env_id",
    "box_sampler",
    "find_pixel_wrapper",
    "get_renderer",
    "get_state_sampler",
    "make_pixel_env",
    "register_pixel_env",
    "register_state_sampler",
    "render_states",
    "reset_to_state",
]
