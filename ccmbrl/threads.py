"""Torch thread policy of the command line and the sweep workers.

Measured on the project's 2-core machine (torch 2.13 CPU; the pendulum's E2C, CEM with 200
samples × 4 iterations, horizon 10; fit at batch 32; medians of ``timeit`` repeats, two rounds):

- one CEM step: idle cores (load 0.5) 0.008–0.010 s with 1 thread, 0.010–0.015 s with 2; busy
  cores (load 3.5–5.7, other jobs running) 0.021–0.034 s with 1 thread, 0.16–0.34 s with 2;
- fit: idle cores 520–560 samples/s with 1 thread, 820–880 with 2; busy cores 180–250 samples/s
  with 1 thread, 27–30 with 2.

(Issue 12 measured the same on busy cores: CEM 0.079 s vs 2.8 s, fit 707 vs 101 samples/s.)

So planning (many small ops) never gains from threads and loses 5–35× when the cores are busy;
training gains 1.6× from a second *idle* core and loses 7–8× when it is not. The policy of
``threads="auto"`` (:func:`resolve_threads`):

- planning and evaluation: 1 thread;
- training: the idle cores (CPU count minus the 1-minute load average, rounded) shared among
  the tasks that run at once, at least 1 (so a lone fit on an idle 2-core machine gets 2, and
  gets 1 when other work already keeps the cores busy, or when two sweep workers run at once).

An integer (``--threads N``, ``threads=N``) is used for everything as given.
"""

from __future__ import annotations

import os

__all__ = ["THREAD_WORK", "idle_cores", "resolve_threads", "set_threads"]

#: Kinds of work :func:`resolve_threads` knows.
THREAD_WORK = ("fit", "plan")


def idle_cores() -> int:
    """CPU cores not busy now: the CPU count minus the 1-minute load average (rounded), ≥ 1.

    :return: a core count (the CPU count where the OS gives no load average)
    """
    cpus = os.cpu_count() or 1
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):  # Windows
        return cpus
    return max(1, min(cpus, cpus - int(round(load))))


def resolve_threads(
    threads: int | str | None = "auto", *, work: str = "fit", tasks: int = 1
) -> int:
    """The torch thread count for ``work`` under the policy above.

    :param threads: a positive integer (used as given), or ``"auto"`` / ``None``
    :param work: ``"fit"`` (training) or ``"plan"`` (planning, evaluation, data collection)
    :param tasks: how many such tasks run at once on this machine (sweep workers)
    :return: the number of threads
    """
    if work not in THREAD_WORK:
        raise ValueError(f"work={work!r} is unknown: use one of {THREAD_WORK}")
    if threads is None or (isinstance(threads, str) and threads.strip().lower() == "auto"):
        if work == "plan":
            return 1
        return max(1, idle_cores() // max(1, int(tasks)))
    ok = isinstance(threads, int) or (isinstance(threads, str) and threads.strip().isdigit())
    if isinstance(threads, bool) or not ok or int(threads) < 1:
        raise ValueError(f"threads={threads!r} must be a positive integer or 'auto'")
    n = int(threads)
    return n


def set_threads(threads: int | str | None = "auto", *, work: str = "fit", tasks: int = 1) -> int:
    """Set torch's intra-op thread count by :func:`resolve_threads` and return it.

    :param threads: a positive integer, or ``"auto"`` / ``None``
    :param work: ``"fit"`` or ``"plan"``
    :param tasks: tasks running at once
    :return: the number of threads set
    """
    import torch

    n = resolve_threads(threads, work=work, tasks=tasks)
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n
