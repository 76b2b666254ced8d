"""Shared test settings.

One torch thread: on a 2-core machine, intra-op threads contend with pytest itself and with other
work, and tiny models run faster single-threaded; it also keeps float results bit-stable. It is set
again before every test, since an in-process sweep sets its workers' thread count.
"""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Back to one torch thread before each test."""
    torch.set_num_threads(1)
