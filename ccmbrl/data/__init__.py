"""Transition datasets from pixel envs: ``collect()`` and the memory-mapped ``TransitionDataset``.

A dataset holds triples ``(obs, action, next_obs)`` of stacked frames plus the true ``state`` /
``next_state``, ``reward`` and ``terminated``. It is backed by a :class:`tensordict.TensorDict`;
``save`` writes one raw memory-mappable file per array plus a JSON header with their checksums,
and ``load`` maps them back without reading them into RAM (and without unpickling anything).

The package's modules, by job: :mod:`~ccmbrl.data.dataset` (the ``TransitionDataset`` class),
:mod:`~ccmbrl.data.storage` (the on-disk format: version folders, header, checksums),
:mod:`~ccmbrl.data.collection` (``collect`` from an env) and :mod:`~ccmbrl.data.spaces`
(Gymnasium spaces as JSON).
"""

from ccmbrl.data.collection import collect
from ccmbrl.data.dataset import TransitionDataset
from ccmbrl.data.spaces import space_from_json, space_to_json

# the on-disk format's constants, importable from here as before the package split
from ccmbrl.data.storage import FORMAT, FORMAT_VERSION, HEADER_NAME  # noqa: F401

__all__ = ["TransitionDataset", "collect", "space_from_json", "space_to_json"]
