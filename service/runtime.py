"""Process-wide settings of the numerical libraries, which the ``scanfuse`` command applies before it runs."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from typing import Any

_LIMITS: list[Any] = []  # the limiter, kept so that its limits stay in force
MALLOC_ARENAS = 2
_M_ARENA_MAX = -8  # glibc's mallopt parameter number for the arena limit


def limit_blas_threads() -> None:
    """Give BLAS (OpenBLAS, MKL) one thread.

    OpenBLAS runs a large product (``points @ rotation.T`` of a frame, einsum's batched 3x3 products) on every
    core and then keeps its threads spinning for a while; the compiled (numba) kernels that come next want the
    same cores. Tracking a 7-Scenes frame took 91 ms with BLAS on 2 threads and 45 ms with one
    (benchmarks/bench_tracking.py). The heavy work here is numba's, so BLAS gets one thread.
    """
    if not _LIMITS:
        from threadpoolctl import threadpool_limits

        _LIMITS.append(threadpool_limits(limits=1, user_api="blas"))


def limit_malloc_arenas(arenas: int = MALLOC_ARENAS) -> bool:
    """Cap glibc malloc's arenas at ``arenas``, as MALLOC_ARENA_MAX does; returns whether it did (glibc only; an
    explicit MALLOC_ARENA_MAX in the environment is left to rule).

    glibc gives threads that allocate arenas of their own (up to 8 per core) and seldom returns what they free to
    the system. A server whose fusion worker, refresh threads, live hubs and numba's OpenMP threads all allocate and
    free frame- and snapshot-sized arrays then grows its RSS with time rather than with its cells: the 4-station
    load test (tests/reliability/test_load.py, 2026-12-24) ended at 2111 and 2122 MiB in two runs with glibc's
    default, past its memory model, and at 1747 and 1904 MiB in two runs with 2 arenas, within it. Call it before
    threads start.
    """
    if int(arenas) < 1:
        raise ValueError(f"arenas must be >= 1, got {arenas}")
    if os.environ.get("MALLOC_ARENA_MAX"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(_M_ARENA_MAX, int(arenas)))
    except (OSError, AttributeError):  # not glibc (macOS, musl): nothing to do
        return False
