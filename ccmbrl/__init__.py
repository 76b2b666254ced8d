"""ccmbrl: controllability-constrained model-based RL on Gymnasium and Stable-Baselines3.

Importing the package registers the ``ccmbrl/Pixel*`` Gymnasium ids.
"""

__version__ = "0.1.0"

from ccmbrl import _source_tree  # noqa: E402

# a checkout imported in place of a plain `pip install .`: map envs/ and agents/ as installs do
_source_tree.install(__path__[0])

from ccmbrl import envs as _envs  # noqa: E402,F401  (registers the pixel env ids on import)
