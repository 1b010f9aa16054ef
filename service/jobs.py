"""Background jobs: long computations on a session's cloud (re-sampling, comparison, reconstruction) that the
API starts and the station polls, with progress, a result URL, cancellation and bounded resources.

A job runs on the manager's worker threads (default 1, so jobs queue rather than compete with fusion for the
cores); at most ``max_pending`` of a station wait or run at once (beyond: ``JobsBusy``, HTTP 429), and the
stations take turns, so that one station's queue never holds up another's. Results are files in the job's
folder (``$SCANFUSE_DATA_DIR/jobs/<id>/``, or a temporary folder without a data dir) or small JSON documents;
the oldest finished jobs beyond ``keep`` are forgotten with their files.

With a data dir each job's folder holds its record (``job.json``, replaced atomically at each change of state,
``service.storage.records``),
so a restarted server still lists its jobs and serves the results of finished ones. A job that was queued or
running when the server stopped cannot be resumed (its input, the session's cloud at the time, is gone): it
comes back failed, saying so, to be submitted again.
"""

from __future__ import annotations

import logging
import math
import re
import secrets
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from service.registry import StationRegistry
from service.storage.records import JOB_FILE, clear_job_outputs, load_job, remove_folder, save_job

logger = logging.getLogger("scanfuse.jobs")

JOB_STATES = ("queued", "running", "done", "failed", "cancelled")
Progress = Callable[[float], None]
RECORD = JOB_FILE
JOB_ID = re.compile(r"[0-9a-f]{12}")


STOPPED = "the server stopped before this job ended; submit it again"


class JobNotFound(KeyError):
    """No such job, or another station's."""


class JobsBusy(RuntimeError):
    """Too many jobs waiting or running (HTTP 429)."""


class JobCancelled(Exception):
    """Raised inside a job's work by its progress callback once the job was cancelled."""


@dataclass
class JobResult:
    """What a job's work returns: a JSON summary, and optionally a file with its media type."""

    summary: dict[str, Any]
    path: Path | None = None
    media_type: str = "application/json"


# work(progress, folder) -> JobResult; ValueError: bad input (the job fails with the message)
Work = Callable[[Progress, Path], JobResult]


@dataclass
class Job:
    id: str
    station: str
    session_id: str
    kind: str
    params: dict[str, Any]
    folder: Path
    state: str = "queued"
    progress: float = 0.0
    created: float = field(default_factory=time.time)
    started: float | None = None
    finished: float | None = None
    error: str | None = None
    # "input" (the request could not be computed), "restart" (the server stopped before it ended) or "internal"
    error_kind: str | None = None
    result: JobResult | None = None
    cancel_requested: threading.Event = field(default_factory=threading.Event)
    forgotten: bool = False  # deleted: no longer listed; a running one removes its files when it stops

    def status(self) -> dict[str, Any]:
        elapsed = None
        if self.started is not None:
            elapsed = round((self.finished or time.time()) - self.started, 3)
        return {
            "id": self.id,
            "kind": self.kind,
            "session": self.session_id,
            "state": self.state,
            "progress": round(self.progress, 4),
            "params": self.params,
            "created": self.created,
            "seconds": elapsed,
            "error": self.error,
            "summary": None if self.result is None else self.result.summary,
            "status_url": f"/jobs/{self.id}",
            "result_url": f"/jobs/{self.id}/result",
        }

    def record(self) -> dict[str, Any]:
        """What ``job.json`` holds: all but the cancellation flag, the result as its summary and file name."""
        result = self.result
        return {
            "id": self.id,
            "station": self.station,
            "session_id": self.session_id,
            "kind": self.kind,
            "params": self.params,
            "state": self.state,
            "progress": self.progress,
            "created": self.created,
            "started": self.started,
            "finished": self.finished,
            "error": self.error,
            "error_kind": self.error_kind,
            "summary": None if result is None else result.summary,
            "result_file": None if result is None or result.path is None else result.path.name,
            "media_type": None if result is None else result.media_type,
        }

    @classmethod
    def from_record(cls, record: dict[str, Any], folder: Path) -> Job:
        """The job ``record`` describes (KeyError, TypeError or ValueError when it is not a job record)."""
        if record["state"] not in JOB_STATES or record["id"] != folder.name:
            raise ValueError(f"state {record['state']!r}, id {record['id']!r}")
        result = None
        if record["summary"] is not None:
            path = None if record["result_file"] is None else folder / Path(record["result_file"]).name
            result = JobResult(dict(record["summary"]), path, str(record["media_type"]))
        return cls(
            id=str(record["id"]),
            station=str(record["station"]),
            session_id=str(record["session_id"]),
            kind=str(record["kind"]),
            params=dict(record["params"]),
            folder=folder,
            state=str(record["state"]),
            progress=float(record["progress"]),
            created=float(record["created"]),
            started=None if record["started"] is None else float(record["started"]),
            finished=None if record["finished"] is None else float(record["finished"]),
            error=None if record["error"] is None else str(record["error"]),
            error_kind=None if record["error_kind"] is None else str(record["error_kind"]),
            result=result,
        )


class JobManager(StationRegistry[Job]):
    """The jobs of one app, by id; each visible only to the station that submitted it (``get``, ``list``)."""

    def __init__(self, *, folder: Path | None, workers: int = 1, max_pending: int = 8, keep: int = 32) -> None:
        if workers < 1 or max_pending < 1 or keep < 1:
            raise ValueError("workers, max_pending and keep must be positive")
        self._own_folder = folder is None
        self.folder = Path(tempfile.mkdtemp(prefix="scanfuse-jobs-")) if folder is None else folder / "jobs"
        self.max_pending = max_pending
        self.keep = keep
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="job")
        super().__init__(JobNotFound)  # its lock also guards each job's state
        self._closing = threading.Event()
        self._waiting: dict[str, deque[tuple[Job, Work]]] = {}  # per station, in the order of their turns
        if not self._own_folder:
            self._restore()

    def submit(self, *, station: str, session_id: str, kind: str, params: dict[str, Any], work: Work) -> Job:
        with self._lock:  # a quota per station: one station's jobs never refuse another's, nor show their count
            pending = sum(j.state in ("queued", "running") and j.station == station for j in self._by_id.values())
            if pending >= self.max_pending:
                raise JobsBusy(
                    f"this station has {pending} jobs waiting or running (at most {self.max_pending}, "
                    "SCANFUSE_SERVER__JOBS_PENDING); retry later"
                )
            job_id = secrets.token_hex(6)
            while job_id in self._by_id:
                job_id = secrets.token_hex(6)
            job = Job(job_id, station, session_id, kind, params, folder=self.folder / job_id)
            self._save(job)  # before it is listed: an unwritable data dir refuses the job (OSError)
            self._add(job)
            self._forget_oldest()
            self._waiting.setdefault(station, deque()).append((job, work))
        self._pool.submit(self._run_next)  # one turn per job: the stations take turns (round robin)
        return job

    def delete(self, job_id: str, *, station: str) -> Job:
        """Cancel a job and forget it at once: from now on it is not found. A queued one never runs; a running one
        stops at its next progress report and then removes its files; a finished one's files go now."""
        job = self.get(job_id, station=station)
        job.cancel_requested.set()
        with self._lock:
            job.forgotten = True
            self._remove(job.id)
            if job.state == "queued":
                job.state, job.finished = "cancelled", time.time()
            running = job.state == "running"
        if not running:
            remove_folder(job.folder)
        return job

    def close(self) -> None:
        """Stop: running jobs end at their next progress report, recorded as stopped by the server."""
        self._closing.set()
        self._pool.shutdown(wait=True, cancel_futures=True)
        if self._own_folder:
            remove_folder(self.folder)

    def _run_next(self) -> None:
        """Run the next job of the station whose turn it is; that station then goes to the back of the line."""
        with self._lock:
            station = next(iter(self._waiting))
            queue = self._waiting.pop(station)
            job, work = queue.popleft()
            if queue:
                self._waiting[station] = queue  # re-inserted: last in the dict's order
        self._run(job, work)

    def _run(self, job: Job, work: Work) -> None:
        with self._lock:
            if job.state != "queued":  # deleted while queued
                return
            job.state, job.started = "running", time.time()
            self._save_or_log(job)

        def progress(fraction: float) -> None:
            if job.cancel_requested.is_set() or self._closing.is_set():
                raise JobCancelled(job.id)
            job.progress = max(job.progress, min(1.0, max(0.0, float(fraction))))

        try:
            job.folder.mkdir(parents=True, exist_ok=True)
            result = work(progress, job.folder)
        except JobCancelled:
            if job.cancel_requested.is_set():
                self._finish(job, "cancelled")
            else:
                self._finish(job, "failed", error=STOPPED, error_kind="restart")
        except ValueError as exc:  # the input cannot be computed: the station's to fix
            self._finish(job, "failed", error=str(exc), error_kind="input")
        except Exception as exc:  # a bug or an exhausted resource: logged with its traceback
            logger.exception("job %s (%s of session %s) failed", job.id, job.kind, job.session_id)
            self._finish(job, "failed", error=f"{type(exc).__name__}: {exc}", error_kind="internal")
        else:
            not_finite = non_finite_fields(result.summary)
            if not_finite:  # JSON has no NaN or infinity: the input could not be computed
                self._finish(
                    job, "failed", error=f"the result is not finite: {', '.join(not_finite)}", error_kind="input"
                )
                return
            job.result = result
            job.progress = 1.0
            self._finish(job, "done")

    def _finish(self, job: Job, state: str, *, error: str | None = None, error_kind: str | None = None) -> None:
        with self._lock:
            job.state, job.error, job.error_kind, job.finished = state, error, error_kind, time.time()
            forgotten = job.forgotten
        if forgotten:  # deleted while it ran: nothing of it is kept
            remove_folder(job.folder)
            return
        if state != "done":  # its files go; its record stays (when kept) to say how it ended
            remove_folder(job.folder)
        self._save_or_log(job)

    def _save_or_log(self, job: Job) -> None:
        """:meth:`_save` where a full or read-only data dir must not stop the job's course (it is logged)."""
        try:
            self._save(job)
        except OSError as exc:
            logger.error("job %s: cannot record that it is %s: %s", job.id, job.state, exc)

    def _save(self, job: Job) -> None:
        """Write ``job.json`` in the job's folder (atomically), when jobs are kept in a data dir."""
        if self._own_folder:
            return
        save_job(job.folder, job.record())

    def _restore(self) -> None:
        """Load the jobs recorded in the data dir; those that had not ended fail, saying the server stopped."""
        if not self.folder.is_dir():
            return
        for entry in sorted(self.folder.iterdir()):
            if not (entry.is_dir() and JOB_ID.fullmatch(entry.name)):
                logger.warning("jobs: %s is not a job folder; left alone", entry)
                continue
            try:
                job = Job.from_record(load_job(entry), entry)
            except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:  # JSONDecodeError: ValueError
                logger.warning("jobs: %s has no readable record (%s); removed", entry, exc)
                remove_folder(entry)
                continue
            if job.state in ("queued", "running"):
                clear_job_outputs(entry)  # what it had written so far is of no use
                job.state, job.error, job.error_kind, job.finished = "failed", STOPPED, "restart", time.time()
                self._save_or_log(job)
            elif job.state == "done" and job.result is not None and job.result.path is not None:
                if not job.result.path.is_file():
                    job.state, job.error, job.error_kind = "failed", "its result file is missing", "internal"
                    job.result = None
                    self._save_or_log(job)
            self._add(job)
        with self._lock:
            self._forget_oldest()
            restored = len(self._by_id)
        if restored:
            logger.info("jobs: %d restored from %s", restored, self.folder)

    def _forget_oldest(self) -> None:
        """Drop the oldest finished jobs (and their files) beyond ``keep``; called with the lock held."""
        finished = sorted(
            (j for j in self._by_id.values() if j.state in ("done", "failed", "cancelled")),
            key=lambda j: j.created,
        )
        for job in finished[: max(0, len(self._by_id) - self.keep)]:
            self._remove(job.id)
            remove_folder(job.folder)


def non_finite_fields(value: Any, path: str = "") -> list[str]:
    """The dotted paths of the NaN or infinite floats in a JSON-like ``value`` (dicts, lists, numbers)."""
    if isinstance(value, float):
        return [] if math.isfinite(value) else [path or "the result"]
    if isinstance(value, dict):
        return [p for k, v in value.items() for p in non_finite_fields(v, f"{path}.{k}" if path else str(k))]
    if isinstance(value, list | tuple):
        return [p for i, v in enumerate(value) for p in non_finite_fields(v, f"{path}[{i}]")]
    return []
