"""The records of sessions and jobs: one JSON file in each one's folder, replaced whole at each change.

- ``<data_dir>/sessions/<id>/session.json``: a session's owner, source, fusion parameters and state (beside a
  push session's journal, ``service.storage.journal``), with the time it was saved;
- ``<data_dir>/jobs/<id>/job.json``: a job's record (``service.jobs.Job.record``), beside its result file.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Any

from service.storage.files import fsync_folder, make_folder, write_atomic

logger = logging.getLogger("scanfuse.journal")
SESSION_FILE = "session.json"
JOB_FILE = "job.json"


def save_session(folder: Path, data: dict[str, Any]) -> None:
    """Write ``folder/session.json``: ``data`` and the time it was saved (a new folder made durable first)."""
    make_folder(folder)
    write_atomic(folder / SESSION_FILE, json.dumps({**data, "saved": time.time()}, indent=2) + "\n")


def load_sessions(root: Path) -> list[tuple[Path, dict[str, Any]]]:
    """(folder, session.json) of every saved session under ``root``; unreadable ones are skipped with a warning."""
    out = []
    for path in sorted(root.glob(f"*/{SESSION_FILE}")):
        try:
            out.append((path.parent, json.loads(path.read_text())))
        except (OSError, json.JSONDecodeError) as exc:
            logger.warning("%s: cannot restore this session: %s", path, exc)
    return out


def save_job(folder: Path, record: dict[str, Any]) -> None:
    """Write ``folder/job.json``."""
    make_folder(folder)
    write_atomic(folder / JOB_FILE, json.dumps(record))


def load_job(folder: Path) -> Any:
    """What ``folder/job.json`` holds (OSError when it cannot be read, ValueError when it is not JSON)."""
    return json.loads((folder / JOB_FILE).read_text())


def clear_job_outputs(folder: Path) -> None:
    """Remove everything in a job's folder but its record (what an interrupted job had written so far)."""
    for path in folder.iterdir():
        if path.is_dir():
            shutil.rmtree(path, ignore_errors=True)
        elif path.name != JOB_FILE:
            with contextlib.suppress(OSError):
                path.unlink()


def remove_folder(folder: Path) -> None:
    """Remove a session's or a job's folder with everything in it (what cannot be removed is left)."""
    shutil.rmtree(folder, ignore_errors=True)


def discard_folder(folder: Path, trash: Path) -> None:
    """Delete a session's folder so that a crash never leaves half of it: renamed into ``trash`` (both folders
    fsync'ed), then removed from there; what a crash leaves in the trash, :func:`empty_trash` removes."""
    make_folder(trash)
    target = trash / f"{folder.name}-{uuid.uuid4().hex[:8]}"
    try:
        os.rename(folder, target)
    except FileNotFoundError:
        return
    fsync_folder(folder.parent)
    fsync_folder(trash)
    shutil.rmtree(target, ignore_errors=True)


def empty_trash(trash: Path) -> None:
    """Remove what deletes interrupted by a crash left in ``trash``."""
    if trash.is_dir():
        for path in trash.iterdir():
            shutil.rmtree(path, ignore_errors=True)
