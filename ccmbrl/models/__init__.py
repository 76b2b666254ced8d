"""World models: the :class:`WorldModel` interface, :class:`E2C`, :class:`AE`, :class:`MLP`
(state observations) and the registry."""

from ccmbrl.models.ae import AE
from ccmbrl.models.base import (
    MODELS,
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

__all__ = [
    "AE",
    "E2C",
    "FrameAE",
    "MLP",
    "MODELS",
    "PRESETS",
    "WorldModel",
    "from_model_action",
    "model_class",
    "register_model",
    "space_action_dim",
    "to_model_action",
]
