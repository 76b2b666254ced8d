"""``python -m ccmbrl``: the ``ccmbrl`` command line (:func:`ccmbrl.cli.main`), e.g.
``python -m ccmbrl demo``, for an environment whose console scripts are not on the path."""

import sys

from ccmbrl.cli import main

if __name__ == "__main__":
    sys.exit(main())
