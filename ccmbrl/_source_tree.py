"""Import ``ccmbrl.envs`` and ``ccmbrl.agents`` from a source checkout, whatever is installed.

In the repository, ``envs/`` and ``agents/`` sit beside ``ccmbrl/`` (the design card's layout);
an install maps them into the package through ``[tool.setuptools.package-dir]``. When Python
imports ``ccmbrl`` from the checkout itself (its folder is first on ``sys.path``: the current
directory, ``python -m``, a test run) but the installed copy was a plain ``pip install .``, the
package found is the checkout's ``ccmbrl/``, which has no ``envs`` inside, and ``import ccmbrl``
failed with "cannot import name 'envs' from partially initialized module 'ccmbrl'".

:func:`install` adds a finder that maps exactly those two subpackages to the checkout's folders,
the way setuptools' editable finder does. It is consulted first: the ``ccmbrl/`` being imported
is this checkout's, so its ``envs/`` and ``agents/`` are the ones that belong to it. Consulted
last, an editable install of *another* checkout (a copy of the tree on ``PYTHONPATH``, a second
clone) mapped them to that one's folders, and the copy ran its own ``ccmbrl/`` with the other
checkout's env records and agent, silently. A wheel's ``ccmbrl/`` has ``envs/`` inside and gets
no finder.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.util
import sys
from pathlib import Path

#: Subpackage name → folder, relative to the checkout's root.
MAPPED = {"ccmbrl.envs": "envs", "ccmbrl.agents": "agents"}


class _CheckoutFinder(importlib.abc.MetaPathFinder):
    """Finds ``ccmbrl.envs`` / ``ccmbrl.agents`` in one checkout's ``envs/`` / ``agents/``."""

    def __init__(self, root: Path) -> None:
        self.root = root

    def find_spec(self, fullname: str, path: object = None, target: object = None):
        folder = MAPPED.get(fullname)
        if folder is None:
            return None
        init = self.root / folder / "__init__.py"
        if not init.is_file():
            return None
        return importlib.util.spec_from_file_location(
            fullname, init, submodule_search_locations=[str(init.parent)]
        )


def install(package_dir: str | Path) -> bool:
    """Add the finder when ``package_dir`` (``ccmbrl/``) is a checkout's, without ``envs/``.

    :param package_dir: the folder of the ``ccmbrl`` package being imported
    :return: whether a finder was added (``False`` for an installed package or when present)
    """
    here = Path(package_dir).resolve()
    root = here.parent
    in_checkout = (root / "pyproject.toml").is_file() and all(
        (root / folder / "__init__.py").is_file() for folder in MAPPED.values()
    )
    if not in_checkout or (here / "envs").is_dir():
        return False
    if any(isinstance(f, _CheckoutFinder) and f.root == root for f in sys.meta_path):
        return False
    sys.meta_path.insert(0, _CheckoutFinder(root))
    return True
