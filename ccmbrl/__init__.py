"""ccmbrl: controllability-constrained model-based RL on Gymnasium and Stable-Baselines3.

Importing the package registers the ``ccmbrl/Pixel*`` Gymnasium ids.
"""

__version__ = "0.1.0"

from ccmbrl import envs as _envs  # noqa: E402,F401  (registers the pixel env ids on import)
