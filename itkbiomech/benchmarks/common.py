"""What every benchmark records beside its timings: the machine, medians, peak memory."""

from __future__ import annotations

import os
import platform
import statistics
import sys
import time
from importlib.metadata import version

import numba
import numpy as np
import scipy

__all__ = ["machine_info", "median", "median_time", "peak_memory_mb"]


# ----------------------------------------------------------------- helpers
def _version(dist: str):
    try:
        return version(dist)
    except Exception:
        return None


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _memory_gib():
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemTotal:"):
                    return round(int(line.split()[1]) / 1024 ** 2, 1)
    except OSError:
        pass
    try:
        return round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 1024 ** 3, 1)
    except (ValueError, OSError, AttributeError):
        return None


def machine_info() -> dict:
    """CPU, memory, library versions and thread settings of this process."""
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = None
    env_names = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS",
                 "NUMBA_NUM_THREADS", "MKL_THREADING_LAYER", "OPENBLAS_CORETYPE",
                 "NUMBA_THREADING_LAYER")
    try:
        numba_threads = int(numba.get_num_threads())
    except Exception:
        numba_threads = None
    return {
        "cpu_model": _cpu_model(),
        "cores": os.cpu_count(),
        "cores_available": affinity,
        "memory_gib": _memory_gib(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "numba": numba.__version__,
        "numba_threads": numba_threads,
        "pypardiso": _version("pypardiso"),
        "mkl": _version("mkl"),
        "pymetis": _version("pymetis"),
        "thread_env": {k: os.environ[k] for k in env_names if k in os.environ},
    }


def median(xs):
    return float(statistics.median(xs)) if xs else None


def median_time(fn, repeats: int):
    """Run ``fn`` ``repeats`` times: (median seconds, all times, the last result)."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(statistics.median(times)), times, out


def peak_memory_mb() -> float:
    """Peak resident memory of this process (MB)."""
    import resource  # Unix only: imported here, so that the CLI starts on any platform

    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # Linux reports KiB, macOS bytes
    return round(r / (1024.0 ** 2) if sys.platform == "darwin" else r / 1024.0, 1)

