"""World models: the :class:`WorldModel` interface, :class:`E2C`, :class:`AE` and the registry."""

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

__all__ = [
    "AE",
    "E2C",
    "MODELS",
    "PRESETS",
    "WorldModel",
    "from_model_action",
    "model_class",
    "register_model",
    "space_action_dim",
    "to_model_action",
]
