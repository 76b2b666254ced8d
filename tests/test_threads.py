"""The torch thread policy (ccmbrl.threads): planning on one thread, training on idle cores."""

import pytest
import torch

from ccmbrl import threads


def test_planning_uses_one_thread_whatever_the_load():
    assert threads.resolve_threads("auto", work="plan") == 1
    assert threads.resolve_threads(None, work="plan") == 1


def test_training_uses_the_idle_cores_shared_among_tasks(monkeypatch):
    monkeypatch.setattr(threads.os, "cpu_count", lambda: 8)
    monkeypatch.setattr(threads.os, "getloadavg", lambda: (2.2, 0.0, 0.0))
    assert threads.idle_cores() == 6
    assert threads.resolve_threads("auto", work="fit") == 6
    assert threads.resolve_threads("auto", work="fit", tasks=4) == 1
    monkeypatch.setattr(threads.os, "getloadavg", lambda: (9.0, 0.0, 0.0))  # busy: never 0
    assert threads.resolve_threads("auto", work="fit") == 1


def test_explicit_counts_and_bad_values():
    assert threads.resolve_threads(3, work="plan") == 3
    assert threads.resolve_threads("2") == 2
    for bad in (0, -1, "x", "1.5", True):
        with pytest.raises(ValueError, match="positive integer or 'auto'"):
            threads.resolve_threads(bad)
    with pytest.raises(ValueError, match="work="):
        threads.resolve_threads(1, work="train")


def test_set_threads_sets_torch():
    assert threads.set_threads(2, work="fit") == 2 and torch.get_num_threads() == 2
    assert threads.set_threads("auto", work="plan") == 1 and torch.get_num_threads() == 1
