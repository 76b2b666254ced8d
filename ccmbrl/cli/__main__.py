"""``python -m ccmbrl.cli``: the ``ccmbrl`` command."""

import sys

from ccmbrl.cli import main

sys.exit(main())
