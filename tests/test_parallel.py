"""``core.parallel.map_forked``: the serial result, in order, from forked workers that see the
parent's state without pickling it; errors come back; a worker's own call runs in place."""

import os
import threading

import pytest

from garverse.core.parallel import map_forked, usable_workers

fork_only = pytest.mark.skipif(usable_workers(2, 2) < 2, reason="needs fork and 2 CPUs")


def test_serial_fallback_is_the_list_comprehension():
    assert map_forked(lambda x: x * x, [3, 1, 2], workers=1) == [9, 1, 4]
    assert map_forked(lambda x: x, [], workers=2) == []


def test_workers_are_capped_and_checked():
    assert usable_workers(8, 1) == 1
    assert 1 <= usable_workers(8, 8) <= (os.cpu_count() or 1)
    with pytest.raises(ValueError, match="workers"):
        usable_workers(0, 3)


@fork_only
def test_forked_results_match_serial_in_order_and_come_from_other_processes():
    lock = threading.Lock()  # unpicklable state the workers see through the fork

    def job(x):
        with lock:
            return x * 10, os.getpid()

    out = map_forked(job, list(range(7)), workers=2)
    assert [v for v, _ in out] == [x * 10 for x in range(7)]
    assert all(pid != os.getpid() for _, pid in out)


@fork_only
def test_an_error_in_a_worker_is_raised_in_the_caller():
    def job(x):
        if x == 2:
            raise ValueError(f"bad item {x}")
        return x

    with pytest.raises(ValueError, match="bad item 2"):
        map_forked(job, [0, 1, 2, 3], workers=2)


@fork_only
def test_a_call_inside_a_worker_runs_in_that_worker():
    def inner(x):
        return os.getpid()

    def outer(x):
        pids = map_forked(inner, [0, 1], workers=2)
        return os.getpid(), pids

    for pid, inner_pids in map_forked(outer, [0, 1], workers=2):
        assert inner_pids == [pid, pid]


@fork_only
def test_preloaded_modules_are_imported_before_the_fork():
    import sys

    sys.modules.pop("colorsys", None)

    def job(x):
        return "colorsys" in sys.modules  # without importing it

    assert map_forked(job, [0, 1], workers=2, preload=("colorsys",)) == [True, True]
    assert "colorsys" in sys.modules


@fork_only
def test_a_dead_worker_falls_back_to_this_process():
    parent = os.getpid()

    def job(x):
        if os.getpid() != parent:
            os._exit(1)  # the worker dies without a word
        return x + 1

    assert map_forked(job, [1, 2, 3], workers=2) == [2, 3, 4]
