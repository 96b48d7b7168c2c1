"""Where and on how many threads torch computes: one policy, in one place.

On the project's 2-core machines torch with 2 threads and any other load slows 10-20x
(oversubscription, ``shared/notes/environment.md``), so every entry point runs torch on one thread
and parallelises with processes. ``GARVERSE_TORCH_THREADS`` overrides the count (e.g. on a larger
machine running one process). Models and the body adapter take a ``device``; only "cpu" is tested.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

#: Environment variable that overrides the torch thread count.
THREADS_ENV = "GARVERSE_TORCH_THREADS"
#: Threads per process when nothing says otherwise.
DEFAULT_THREADS = 1


@dataclass(frozen=True)
class ComputeConfig:
    """Device and threads of a stage or model.

    Attributes:
        device: torch device string ("cpu"; CUDA devices work where torch has them, untested here).
        num_threads: torch intra-op threads per process; None: ``$GARVERSE_TORCH_THREADS`` or 1.
    """

    device: str = "cpu"
    num_threads: int | None = None


def resolve_threads(num_threads: int | None = None) -> int:
    """The thread count the policy gives: the argument, else ``$GARVERSE_TORCH_THREADS``, else 1."""
    if num_threads is None:
        env = os.environ.get(THREADS_ENV, "").strip()
        num_threads = int(env) if env else DEFAULT_THREADS
    if num_threads < 1:
        raise ValueError(f"thread count must be >= 1, got {num_threads}")
    return num_threads


def configure_threads(num_threads: int | None = None) -> int:
    """Apply the thread policy to this process (torch, and OpenMP/MKL for child processes that have
    not set theirs). Call at the start of an entry point or worker. Returns the count used."""
    import torch

    n = resolve_threads(num_threads)
    os.environ.setdefault("OMP_NUM_THREADS", str(n))
    os.environ.setdefault("MKL_NUM_THREADS", str(n))
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n
