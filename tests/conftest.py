"""Shared test settings.

One torch thread: on a 2-core machine, intra-op threads contend with pytest itself and with other
work, and tiny models run faster single-threaded; it also keeps float results bit-stable.
"""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import torch  # noqa: E402

torch.set_num_threads(1)
