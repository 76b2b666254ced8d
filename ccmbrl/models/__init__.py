"""World models: the :class:`WorldModel` interface, :class:`E2C`, :class:`AE`, :class:`MLP`
(state observations), :class:`FrameAE` (the default pixel model, built from the parts in
:mod:`ccmbrl.models.frame_parts`) and the registry."""

from ccmbrl.models.ae import AE
from ccmbrl.models.base import (
    MODELS,
    Stage,
    WorldModel,
    from_model_action,
    model_class,
    register_model,
    space_action_dim,
    to_model_action,
)
from ccmbrl.models.e2c import E2C, PRESETS
from ccmbrl.models.frame_ae import FrameAE
from ccmbrl.models.mlp import MLP

#: The world model built for image observations when none is named (the agent, the CLI).
DEFAULT_PIXEL_MODEL = "FrameAE"


def default_model_name(observation_space: object) -> str:
    """The world model every entry point builds for an observation space when none is named.

    :param observation_space: the env's observation space
    :return: ``"MLP"`` for flat state observations ``(d,)``, :data:`DEFAULT_PIXEL_MODEL` for images
    """
    shape = getattr(observation_space, "shape", None) or ()
    return "MLP" if len(shape) == 1 else DEFAULT_PIXEL_MODEL


__all__ = [
    "AE",
    "DEFAULT_PIXEL_MODEL",
    "E2C",
    "FrameAE",
    "MLP",
    "MODELS",
    "PRESETS",
    "Stage",
    "WorldModel",
    "default_model_name",
    "from_model_action",
    "model_class",
    "register_model",
    "space_action_dim",
    "to_model_action",
]
