"""Fuzz the MCAP readers: ``ingest.recording.RecordingReader`` (a recording folder whose depth.mcap is the
input) and ``service.storage.journal.read_journal`` (a session journal whose depth.mcap is the input). The reader
may refuse with IngestError / ValueError; read_journal must never raise (it keeps what precedes damage)."""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fuzz._harness import main, sample_frames

_FOLDERS: dict[str, Path] = {}


def _folders() -> dict[str, Path]:
    """A recording folder and a journal folder (their calibration, manifest, frames.jsonl), made once."""
    if not _FOLDERS:
        from ingest.recording import DEPTH_STREAM
        from ingest.sample_data import DEFAULT_RECORDING, sample_path
        from service.storage.journal import SessionJournal

        root = Path(tempfile.mkdtemp(prefix="scanfuse-fuzz-mcap-"))
        recording = root / "recording"
        shutil.copytree(sample_path(DEFAULT_RECORDING), recording)
        (recording / DEPTH_STREAM).unlink()
        journal = SessionJournal(root / "journal")
        for frame in sample_frames(3):
            journal.append(frame)
        journal.close()
        _FOLDERS.update(recording=recording, journal=root / "journal")
    return _FOLDERS


def one_input(data: bytes) -> None:
    from ingest import IngestError
    from ingest.recording import DEPTH_STREAM, RecordingReader
    from service.storage.journal import read_journal

    folders = _folders()
    (folders["recording"] / DEPTH_STREAM).write_bytes(data)
    try:
        for _frame in RecordingReader(folders["recording"], use_poses=False):
            pass
    except (IngestError, ValueError):
        pass
    (folders["journal"] / DEPTH_STREAM).write_bytes(data)
    read_journal(folders["journal"])


def seeds() -> list[bytes]:
    """A journal's MCAP (an LZ4 chunk per frame, as the server writes it) and a DepthAI RecordMessage one."""
    from ingest.depthai_io import calibration_for_intrinsics
    from ingest.recording import DEPTH_STREAM, Manifest, write_recording

    folder = _folders()["journal"]
    out = [(folder / DEPTH_STREAM).read_bytes()]
    frames = sample_frames(2)
    height, width = frames[0].depth.shape
    calibration = calibration_for_intrinsics(K=frames[0].K, width=width, height=height, board="fuzz")
    with tempfile.TemporaryDirectory() as staging:
        write_recording(frames, Path(staging) / "r", calibration=calibration, manifest=Manifest())
        out.append((Path(staging) / "r" / DEPTH_STREAM).read_bytes())
    return out


if __name__ == "__main__":
    main(
        "mcap",
        one_input,
        seeds,
        instrument=["ingest.recording", "service.storage.journal", "service.storage.frame_records", "mcap"],
    )
