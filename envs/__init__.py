"""ccmbrl.envs: pixel-observation wrappers, fast renderers, state samplers, and one record per env.

Every fact ccmbrl knows about an env lives in its :class:`EnvRecord`, registered once with
:func:`register_env`; ``RENDERERS``, ``BUILTIN_PIXEL_ENVS`` and ``ccmbrl.tasks.TASKS`` are
read-only views of the records. Importing this package (``import ccmbrl`` does) registers the
records of ``Pendulum-v1``, ``CartPole-v1``, ``Acrobot-v1``, ``MountainCar-v0`` and
``MountainCarContinuous-v0`` and their pixel ids ``ccmbrl/PixelPendulum-v1``,
``ccmbrl/PixelCartPole-v1``, ``ccmbrl/PixelAcrobot-v1``, ``ccmbrl/PixelMountainCar-v0`` and
``ccmbrl/PixelMountainCarContinuous-v0``.
"""

from ccmbrl.envs import builtin as _builtin  # noqa: F401  (registers the built-in records)
from ccmbrl.envs.record import CONFIGURATION_KINDS, EnvRecord, RecordView, StateSampler
from ccmbrl.envs.registration import (
    BUILTIN_PIXEL_ENVS,
    ENV_RECORDS,
    get_env_record,
    make_pixel_env,
    register_env,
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
    "CONFIGURATION_KINDS",
    "ENV_RECORDS",
    "RENDERERS",
    "AcrobotRenderer",
    "CartPoleRenderer",
    "EnvRecord",
    "MountainCarRenderer",
    "PendulumRenderer",
    "PixelObservation",
    "RecordView",
    "Renderer",
    "StateSampler",
    "base_env_id",
    "box_sampler",
    "find_pixel_wrapper",
    "get_env_record",
    "get_renderer",
    "get_state_sampler",
    "make_pixel_env",
    "register_env",
    "register_pixel_env",
    "register_state_sampler",
    "render_states",
    "reset_to_state",
]
