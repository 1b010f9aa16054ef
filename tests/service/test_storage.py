"""The one durable write that session and job records share: a file replaced whole or not at all, made durable
(the file fsync'ed before the rename, the folder after it)."""

from __future__ import annotations

import errno
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from service.sessions import SessionManager
from service.storage.files import write_atomic
from service.storage.records import JOB_FILE, SESSION_FILE, load_job, load_sessions, save_job, save_session

ROOT = Path(__file__).resolve().parents[2]


def test_readers_see_the_old_file_or_the_new_one_never_a_mix(tmp_path: Path) -> None:
    path = tmp_path / "record.json"
    versions = [bytes([ord("a") + i]) * 300_000 for i in range(3)]
    write_atomic(path, versions[0])
    seen: set[bytes] = set()
    torn: list[int] = []
    done = threading.Event()

    def read() -> None:
        while not done.is_set():
            data = path.read_bytes()
            if data not in versions:
                torn.append(len(data))
            seen.add(data[:1])

    reader = threading.Thread(target=read)
    reader.start()
    try:
        for i in range(40):
            write_atomic(path, versions[i % 3])
    finally:
        done.set()
        reader.join()
    assert torn == []
    assert len(seen) >= 2  # the reader did see the file change
    assert path.read_bytes() == versions[39 % 3]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["record.json"]  # no partial copy left behind


def test_a_write_that_fails_leaves_the_old_file_and_no_partial_copy(tmp_path: Path) -> None:
    """A real EFBIG (the file-size limit, in a child process that ignores SIGXFSZ), as a full disk would fail it."""
    path = tmp_path / "session.json"
    path.write_text('{"state": "running"}\n')
    child = (
        "import resource, signal, sys\n"
        "from pathlib import Path\n"
        "from service.storage.files import write_atomic\n"
        "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
        "resource.setrlimit(resource.RLIMIT_FSIZE, (4096, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))\n"
        "try:\n"
        "    write_atomic(Path(sys.argv[1]), 'x' * 100_000)\n"
        "except OSError as exc:\n"
        "    print(exc.errno)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-c", child, str(path)], capture_output=True, text=True, env=env, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == str(errno.EFBIG)
    assert path.read_text() == '{"state": "running"}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["session.json"]


def test_the_file_is_synced_before_the_rename_and_the_folder_after(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The real os.fsync and os.replace, watched: what each fsync'ed descriptor was, in order."""
    events: list[tuple[str, str]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd: int) -> None:
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def replace(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
        events.append(("replace", os.fspath(dst)))
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    save_session(tmp_path / "s", {"id": "s", "state": "running"})
    folder = str((tmp_path / "s").resolve())
    assert events == [
        ("fsync", str(tmp_path.resolve())),  # the new folder's entry
        ("fsync", f"{folder}/.{SESSION_FILE}.partial"),
        ("replace", f"{tmp_path / 's' / SESSION_FILE}"),
        ("fsync", folder),
    ]


def test_session_and_job_records_read_back_as_written(tmp_path: Path) -> None:
    save_session(tmp_path / "sessions" / "a", {"id": "a", "station": "alpha", "voxel_size": 0.01})
    save_job(tmp_path / "jobs" / "b", {"id": "b", "state": "done", "summary": {"points": 3}})
    [(folder, session)] = load_sessions(tmp_path / "sessions")
    assert folder == tmp_path / "sessions" / "a"
    assert {k: session[k] for k in ("id", "station", "voxel_size")} == {
        "id": "a",
        "station": "alpha",
        "voxel_size": 0.01,
    }
    assert isinstance(session["saved"], float)
    assert load_job(tmp_path / "jobs" / "b") == {"id": "b", "state": "done", "summary": {"points": 3}}
    assert (tmp_path / "jobs" / "b" / JOB_FILE).read_text() == '{"id": "b", "state": "done", "summary": {"points": 3}}'


def test_new_folders_renames_and_deletes_are_made_durable_in_their_folders(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 15, item 10: a new session folder (and sessions/) is fsync'ed in the folder above it; a delete renames
    the folder into the trash and fsyncs both folders before it removes anything; a restore empties the trash."""
    events: list[tuple[str, str]] = []
    real_fsync, real_rename = os.fsync, os.rename

    def fsync(fd: int) -> None:
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def rename(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
        events.append(("rename", f"{os.fspath(src)} -> {os.fspath(dst)}"))
        real_rename(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "rename", rename)
    data = tmp_path.resolve() / "data"
    data.mkdir()
    manager = SessionManager(queue_size=2, region_options={}, points_options={}, data_dir=data)
    session = manager.create(station="s", source={"kind": "push"}, voxel_size=0.01, fidelity=True)
    folder = data / "sessions" / session.id
    assert events[:2] == [("fsync", str(data)), ("fsync", str(data / "sessions"))]
    assert ("fsync", str(folder)) in events

    events.clear()
    manager.delete(session.id, station="s")
    [(_, moved)] = [event for event in events if event[0] == "rename"]
    source, target = moved.split(" -> ")
    assert source == str(folder) and Path(target).parent == data / "trash"
    after = events[events.index(("rename", moved)) :]
    assert after[1:] == [("fsync", str(data / "sessions")), ("fsync", str(data / "trash"))]
    assert not folder.exists() and list((data / "trash").iterdir()) == []

    (data / "trash" / "left-by-a-crash").mkdir()
    (data / "trash" / "left-by-a-crash" / "depth.mcap").write_bytes(b"x")
    SessionManager(queue_size=2, region_options={}, points_options={}, data_dir=data).restore()
    assert list((data / "trash").iterdir()) == []
