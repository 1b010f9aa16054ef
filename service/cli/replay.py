"""``scanfuse replay``: a whole recording or dataset folder fused; cloud.ply, regions.json and summary.json."""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from collections.abc import Iterable, Sized
from pathlib import Path
from typing import TYPE_CHECKING, Any

from service.cli.common import Commands, fail

if TYPE_CHECKING:
    from fusion import CloudSnapshot
    from fusion.regions import Region
    from ingest import Frame
    from service.pipeline import ScanSession, SessionSummary

NAME = "scanfuse replay"


def add_parser(commands: Commands) -> None:
    parser = commands.add_parser(
        "replay", help="fuse a whole recording or dataset folder; write cloud.ply, regions.json, summary.json"
    )
    parser.add_argument("source", type=Path, nargs="?", default=None, help="recording or dataset (default: shipped)")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: $SCANFUSE_OUT_DIR/replay)")
    parser.add_argument("--voxel", type=float, default=None, help="cell size in metres (default 0.01)")
    parser.add_argument("--no-fidelity", action="store_true", help="weight every observation equally")
    parser.add_argument("--frames", type=int, default=None, help="stop after this many frames")
    parser.add_argument(
        "--no-poses",
        action="store_true",
        help="drop the recorded poses: track the camera against the fused model (the tracking state is in the "
        "progress line; summary.json compares the poses found with the recorded ones)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from fusion.regions import low_confidence_regions
    from ingest import IngestError, open_source
    from ingest.sample_data import DEFAULT_RECORDING, sample_path
    from service.applications import frame_source_kind
    from service.cli.progress import Progress
    from service.pipeline import ScanSession, replay
    from service.settings import Settings, points_options

    settings = Settings()
    source = args.source if args.source is not None else sample_path(DEFAULT_RECORDING)
    out = args.out if args.out is not None else settings.out_dir / "replay"
    voxel = args.voxel if args.voxel is not None else settings.fusion.voxel_size_m
    if not voxel > 0:
        return fail(NAME, f"--voxel must be positive, got {voxel}", 2)
    start = time.perf_counter()
    try:
        kind = frame_source_kind(source)
        frames: Iterable[Frame] = open_source(kind, path=source)
        total = len(frames) if isinstance(frames, Sized) else getattr(frames, "frame_count", None)
        if args.frames is not None:
            frames = itertools.islice(frames, args.frames)
            total = min(total, args.frames) if total else args.frames
        recorded: dict[int, Any] = {}
        if args.no_poses:
            frames = _without_poses(frames, recorded)
        fidelity = settings.fusion.fidelity and not args.no_fidelity
        session = ScanSession(
            voxel_size=voxel,
            fidelity=fidelity,
            points_options=points_options(settings),
            kernel_sigma_cells=settings.fusion.kernel_sigma_cells,
            tracking_options=settings.tracking.model_dump(),
        )
        sys.stdout.write(f"{NAME}: {kind} {source} -> {out}/ ({voxel * 100:g} cm cells)\n")
        with Progress(NAME, total=total) as progress:
            summary = replay(
                frames,
                session,
                progress=lambda outcome: progress.step(accepted=outcome.accepted, tracking=outcome.tracking),
            )
    except (IngestError, ValueError) as exc:
        return fail(NAME, str(exc))
    tracked = _tracking_summary(session, recorded) if args.no_poses else None
    snapshot = session.snapshot()
    regions = low_confidence_regions(snapshot, **settings.regions.model_dump())
    try:
        result = write_outputs(
            out, source=source, summary=summary, snapshot=snapshot, regions=regions, start=start, tracking=tracked
        )
    except OSError as exc:
        return fail(NAME, f"cannot write into {out}: {exc}")
    deciles = result["confidence_deciles"] or []
    spread = f" (10/50/90 %: {deciles[1]:.2f} / {deciles[5]:.2f} / {deciles[9]:.2f})" if deciles else ""
    sys.stdout.write(
        f"done: {summary.frames} frames ({summary.frames_rejected} rejected), {len(snapshot)} fused points, "
        f"mean confidence {result['mean_confidence']}{spread}, {len(regions)} low-confidence regions, "
        f"{result['seconds']:.1f} s -> {out.resolve()}\n"
    )
    if tracked is not None:
        error = tracked["error_vs_recorded_m"]
        versus = (
            f"; vs the recorded poses: rms {error['rms'] * 100:.1f} cm, max {error['max'] * 100:.1f} cm"
            if error
            else ""
        )
        sys.stdout.write(
            f"tracking: {tracked['state']}, {tracked['fused']} of {tracked['frames']} frames fused{versus}\n"
        )
    return 0


def _without_poses(frames: Iterable[Frame], recorded: dict[int, Any]) -> Iterable[Frame]:
    """The frames with their poses dropped; ``recorded`` collects the poses by seq (to compare at the end)."""
    import dataclasses

    for frame in frames:
        if frame.pose is not None:
            recorded[frame.seq] = frame.pose
        yield dataclasses.replace(frame, pose=None)


def _tracking_summary(session: ScanSession, recorded: dict[int, Any]) -> dict[str, Any]:
    """The tracking state at the end, frames fused, and the fused poses' distance from the recorded ones (in the
    first fused frame's world, which the session's world is)."""
    import numpy as np

    poses = session.tracked_poses
    first = next(iter(poses), None)
    errors = []
    if first is not None and first in recorded:
        origin = np.linalg.inv(recorded[first])
        errors = [
            float(np.linalg.norm(pose[:3, 3] - (origin @ recorded[seq])[:3, 3]))
            for seq, pose in poses.items()
            if seq in recorded
        ]
    return {
        "state": session.tracking,
        "frames": session.summary.frames,
        "fused": session.summary.frames_integrated,
        "error_vs_recorded_m": {"rms": float(np.sqrt(np.mean(np.square(errors)))), "max": max(errors)}
        if errors
        else None,
    }


def write_outputs(
    out: Path,
    *,
    source: Path,
    summary: SessionSummary,
    snapshot: CloudSnapshot,
    regions: list[Region],
    start: float,
    tracking: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """cloud.ply, regions.json and summary.json into ``out``; returns the summary written."""
    from ingest.ply import write_snapshot_ply
    from service.outputs import cloud_summary, region_to_dict

    out.mkdir(parents=True, exist_ok=True)
    write_snapshot_ply(out / "cloud.ply", snapshot)
    (out / "regions.json").write_text(json.dumps([region_to_dict(r) for r in regions], indent=2) + "\n")
    result = {
        "source": str(source),
        "frames": summary.frames,
        "frames_rejected": summary.frames_rejected,
        "rejected": [{"seq": r.seq, "reason": r.reason} for r in summary.rejected],
        "points": summary.points,
        **cloud_summary(snapshot),
        "regions": len(regions),
        "seconds": round(time.perf_counter() - start, 3),
    }
    if tracking is not None:
        result["tracking"] = tracking
    (out / "summary.json").write_text(json.dumps(result, indent=2) + "\n")
    return result
