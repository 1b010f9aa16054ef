"""Where scanfuse batch's tasks run: a Dask client (a scheduler's address, or a LocalCluster started here), or
:class:`InProcess`, the same calls one after the other in this process."""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from service.batch.store import BatchError

TASK_THREADS = "SCANFUSE_BATCH_TASK_THREADS"
Progress = Callable[[str, int, int], None]  # a job's progress: (stage, done, total)


class Deferred:
    """A task of :class:`InProcess`: run when its result is first asked for (then its inputs are let go)."""

    def __init__(self, function: Callable[..., Any], args: tuple[Any, ...], kwargs: dict[str, Any]) -> None:
        self._call: tuple[Callable[..., Any], tuple[Any, ...], dict[str, Any]] | None = (function, args, kwargs)
        self._value: Any = None

    def result(self) -> Any:
        if self._call is not None:
            function, args, kwargs = self._call
            self._value = function(*(_resolved(a) for a in args), **{k: _resolved(v) for k, v in kwargs.items()})
            self._call = None
        return self._value


def _resolved(item: Any) -> Any:
    return item.result() if isinstance(item, Deferred) else item


class InProcess:
    """Runs the tasks in this process, each when its result is needed: the graph of a Dask run, without a
    cluster. Meant for small inputs: every scan's partial table stays in memory until its tiles are merged."""

    dashboard_link: str | None = None

    def submit(self, function: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Deferred:
        return Deferred(function, args, kwargs)


def settled(executor: Any, future: Any) -> Any:
    """In process, run the task now (so the scan it reads can be let go); on Dask, leave it to the scheduler."""
    if isinstance(executor, InProcess):
        future.result()
    return future


def completed(executor: Any, futures: Sequence[Any]) -> Iterator[Any]:
    """The futures in the order they finish (Dask), or in order (in process)."""
    if isinstance(executor, InProcess):
        yield from futures
        return
    from distributed import as_completed

    yield from as_completed(list(futures))  # type: ignore[no-untyped-call]


@contextmanager
def open_executor(scheduler: str | None) -> Iterator[Any]:
    """An executor for ``scheduler``: None runs in this process; ``local`` or ``local:N`` starts a Dask
    LocalCluster of N single-threaded worker processes (default: one per core); anything else is the address
    of a running Dask scheduler (``tcp://host:8786``)."""
    if scheduler is None:
        yield InProcess()
        return
    from distributed import Client, LocalCluster

    if scheduler == "local" or scheduler.startswith("local:"):
        count = scheduler.partition(":")[2]
        if count and (not count.isdigit() or int(count) < 1):
            raise BatchError(f"--scheduler local:N needs a positive number of workers, got {scheduler!r}")
        workers = int(count) if count else (os.cpu_count() or 1)
        # one thread per worker, numba's too: N workers on N cores, not N x cores threads. (Not NUMBA_NUM_THREADS:
        # numba re-reads it when it compiles and refuses a value other than the pool it started, in a worker.)
        env = {TASK_THREADS: "1", "OMP_NUM_THREADS": "1"}
        with (
            LocalCluster(  # type: ignore[no-untyped-call]
                n_workers=workers, threads_per_worker=1, processes=True, env=env, silence_logs=logging.ERROR
            ) as cluster,
            Client(cluster) as client,  # type: ignore[no-untyped-call]
        ):
            yield client
        return
    try:
        client = Client(scheduler, timeout="10s")  # type: ignore[no-untyped-call]
    except (OSError, TimeoutError) as exc:
        raise BatchError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
    with client:
        yield client


def limit_threads() -> None:
    """Run this task's numba loops on at most $SCANFUSE_BATCH_TASK_THREADS threads (set per calling thread)."""
    value = os.environ.get(TASK_THREADS, "")
    if value.isdigit() and int(value) >= 1:
        import numba

        numba.set_num_threads(min(int(value), numba.config.NUMBA_NUM_THREADS))  # type: ignore[attr-defined]


@contextmanager
def failure_cleanup(executor: Any, futures: list[Any], staging: Path) -> Iterator[None]:
    """On any failure inside: cancel ``futures`` (so no task writes into the removed folder), remove the
    ``staging`` folder, and raise again. ``futures`` may grow inside the block."""
    try:
        yield
    except BaseException:
        if hasattr(executor, "cancel"):
            executor.cancel(futures)
        shutil.rmtree(staging, ignore_errors=True)
        raise
