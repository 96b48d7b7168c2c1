"""Independent jobs of one photo on several cores: forked worker processes.

Torch runs on one thread per process (``core.compute``), and much of a garment's fine level is
Python-level work that holds the GIL (Adam loops over small tensors, open3d queries), so threads
do not use a second core; processes do. The workers are *forked*: they start with the parent's
memory (loaded networks, the body model, the photo), so nothing but the job index is sent to them
and only the results come back (pickled). ``concurrent.futures.ProcessPoolExecutor`` does the
process handling; what it lacks, handing a worker unpicklable state (a registrar closure, a
loaded model) without a pickle round trip, is the module-level ``_TASK`` set just before the fork.

Only on Linux: elsewhere ``fork`` is missing (Windows) or unsafe once system frameworks are
loaded (macOS), and the jobs run one after the other in this process, with the same results.
"""

from __future__ import annotations

import importlib
import logging
import multiprocessing
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Callable, Sequence, TypeVar

log = logging.getLogger(__name__)

T = TypeVar("T")
R = TypeVar("R")

#: (function, items) of the running :func:`map_forked` call, read by the forked workers.
_TASK: tuple[Callable, Sequence] | None = None


def _run(index: int):
    fn, items = _TASK
    return fn(items[index])


def usable_workers(requested: int, num_jobs: int) -> int:
    """How many processes :func:`map_forked` uses: ``requested`` capped by the jobs, the CPUs this
    process may run on, and 1 off Linux."""
    if requested < 1:
        raise ValueError(f"workers must be >= 1, got {requested}")
    if not sys.platform.startswith("linux") or "fork" not in multiprocessing.get_all_start_methods():
        return 1
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(requested, num_jobs, cpus))


def map_forked(fn: Callable[[T], R], items: Sequence[T], workers: int, preload: Sequence[str] = ()) -> list[R]:
    """``[fn(x) for x in items]``, in that order, computed by up to ``workers`` forked processes
    (:func:`usable_workers`; one: in this process). An exception raised by ``fn`` is raised here;
    results must be picklable. If a worker dies (killed, out of memory), the jobs are run again
    here, one after the other. ``preload``: modules ``fn`` imports lazily, imported here before the
    fork so that the workers inherit them (a fresh worker per call would import them each time:
    open3d alone takes ~0.9 s)."""
    global _TASK
    n = usable_workers(workers, len(items))
    if n <= 1:
        return [fn(x) for x in items]
    if _TASK is not None:  # a worker's own job asking for more workers: run it here
        return [fn(x) for x in items]
    for name in preload:
        importlib.import_module(name)
    _TASK = (fn, items)
    try:
        with ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("fork")) as ex:
            return list(ex.map(_run, range(len(items))))
    except BrokenProcessPool as exc:  # a worker died (killed, out of memory): do the jobs here
        log.warning("a worker process died (%s); running the %d jobs in this process", exc, len(items))
    finally:
        _TASK = None
    return [fn(x) for x in items]


__all__ = ["map_forked", "usable_workers"]
