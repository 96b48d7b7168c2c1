"""Which machine a benchmark's figures come from: every benchmark prints this line first.

Figures from different CPUs or thread settings are not comparable, so the CPU model, the cores this
process may use and the thread settings go out with them (and into their JSON where they write one).
"""

from __future__ import annotations

import os
import platform
import sys

_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (Linux), else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def machine_info() -> dict:
    """CPU model, logical cores (all / usable by this process), thread settings, Python, OS."""
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    info = {
        "cpu": cpu_model(),
        "logical_cores": os.cpu_count(),
        "usable_cores": usable,
        "threads": {k: os.environ.get(k, "unset") for k in _THREAD_VARS},
        "python": platform.python_version(),
        "platform": platform.platform(),
    }
    # Only when the benchmark has imported torch already: importing it here would time its start-up.
    if "torch" in sys.modules:
        info["threads"]["torch"] = sys.modules["torch"].get_num_threads()
    return info


def describe_machine(note: str = "") -> str:
    """One line for the top of a benchmark's output; ``note`` adds settings the benchmark makes
    elsewhere (e.g. the threads of its worker processes)."""
    m = machine_info()
    threads = ", ".join(f"{k}={v}" for k, v in m["threads"].items())
    return (f"machine: {m['cpu']}, {m['logical_cores']} logical cores ({m['usable_cores']} usable), "
            f"{threads}{'; ' + note if note else ''}; Python {m['python']}, {m['platform']}")


def print_machine(note: str = "") -> None:
    print(describe_machine(note), flush=True)
