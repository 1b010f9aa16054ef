"""Process-wide settings of the numerical libraries, which the ``scanfuse`` command applies before it runs."""

from __future__ import annotations

from typing import Any

_LIMITS: list[Any] = []  # the limiter, kept so that its limits stay in force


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
