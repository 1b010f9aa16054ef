"""Compile the numba kernels of a server's sessions and jobs once, so that no request pays for it:
``python -m service.warmup``.

numba compiles a kernel at its first call and caches the machine code beside its source (or in
``NUMBA_CACHE_DIR``); later processes load it in milliseconds. Cold, the fused cloud's refresh alone takes about a
minute to compile on a 2-core machine, which a session's first refresh (and the reads waiting on it) would pay.
``make``'s set-up and the Docker image run this once; it fuses a few synthetic frames through the same calls as
a session (back-projection with the frames' own fits, integration, a fresh and an incremental refresh, the live
estimate of the confidence, a live and a full snapshot, tracking frames without poses, the seen-empty layers and
the next views, the maps and the regions, first and updated), runs the jobs the API starts (re-sampling down and
up, comparison, reconstruction) on the result, and prints how long that took.
"""

from __future__ import annotations

import sys
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from fusion import CloudSnapshot


def warm_up() -> float:
    """Run the kernels of a session on small synthetic data; returns the seconds it took."""
    import dataclasses

    from fusion import FusedCloud, cloud_maps_on_plane, low_confidence_regions
    from ingest import DepthFrame, StructuredLightNoise, frame_to_points, open_source
    from ingest.frame_codecs import JOURNAL_UNIT_M
    from ingest.images import metres_to_depth_units
    from service.pipeline import LIVE_MIN_CHANGE

    start = time.perf_counter()
    frames = list(open_source("synthetic", frames=2, width=64, height=48, focal_px=60.0, fps=1000.0))
    cloud = FusedCloud(0.02)
    for frame in frames:
        points = frame_to_points(frame, fit_radius_px=2)
        if isinstance(frame, DepthFrame):
            frame_to_points(dataclasses.replace(frame, noise=StructuredLightNoise()), fit_radius_px=2)  # incidences
            metres_to_depth_units(frame.depth, metres_per_unit=JOURNAL_UNIT_M)  # what a journal stores of it
        cloud.integrate(points.points, points.covariances, pose=frame.pose, confidence=points.confidence)
        cloud.snapshot(refresh=False)
        # the first: new cells summed afresh; the second: old ones updated incrementally, as a live refresh does
        cloud.refresh(min_change=LIVE_MIN_CHANGE)
        cloud.estimate_confidence(0.7, blocks=2)  # what a live view says while the refresh lags (under the lock)
    _warm_tracking()
    _warm_planning()
    snapshot = cloud.snapshot()
    if len(snapshot):
        centre = snapshot.positions.mean(axis=0)
        cloud_maps_on_plane(snapshot, origin=centre, normal=[0, 0, 1], extent=0.2, resolution=(8, 8))
        low_confidence_regions(snapshot)
        _warm_region_updates(snapshot)
        _warm_jobs(snapshot)
    return time.perf_counter() - start


def _warm_region_updates(snapshot: CloudSnapshot) -> None:
    """``update_regions`` as a session calls it: a first query, then one where a single cell moved, which relabels
    the cubes around it only (cubes of 5 cells here, so that there are several)."""
    import dataclasses

    from fusion import update_regions

    state = update_regions(snapshot, max_extent_m=5 * snapshot.voxel_size)
    positions = snapshot.positions.copy()
    positions[0] += 0.1 * snapshot.voxel_size
    update_regions(dataclasses.replace(snapshot, positions=positions), state, max_extent_m=5 * snapshot.voxel_size)


def _warm_jobs(snapshot: CloudSnapshot) -> None:
    """The jobs' kernels (the local fits of Eq. 11 on a cloud's points, the samples' spacing), as the API's
    re-sampling, comparison and reconstruction run them: without this a server's first job compiled them, half a
    minute or more on 2 cores, uncancellable while it did."""
    import tempfile
    from pathlib import Path

    import numpy as np

    from service.applications import compare_surface, reconstruct_points, resample_snapshot

    with tempfile.TemporaryDirectory(prefix="scanfuse-warmup-") as folder:
        resample_snapshot(snapshot, Path(folder) / "down.ply", target=None, max_variation=0.01, up=False, scale=1.5)
        resample_snapshot(snapshot, Path(folder) / "up.ply", target=len(snapshot) + 8, max_variation=None, up=True,
                          scale=1.5)  # fmt: skip
        vertices = snapshot.positions[:3].astype(float)
        compare_surface(snapshot, vertices=vertices, faces=np.array([[0, 1, 2]]), weights=None)
        for resolution in (16, 32):  # the samples' k-th neighbours: few, by brute force; more, on a grid
            reconstruct_points(snapshot.positions.astype(float), Path(folder) / "mesh.ply", resolution=resolution,
                               scale=1.5, iterations=2)  # fmt: skip


def _warm_tracking() -> None:
    """Tracking's kernels, as a session without poses runs them (its frames tracked, fused with their pose's
    covariance)."""
    import dataclasses
    from typing import cast

    from ingest import open_source
    from ingest.sources.synthetic import SyntheticSource
    from service.pipeline import ScanSession

    box = cast(SyntheticSource, open_source("synthetic", scene="box", frames=8, width=160, height=120, focal_px=130.0))
    session = ScanSession(voxel_size=0.02)
    first = dataclasses.replace(box.frame(1), pose=None)  # 45 degrees round: three faces of the box
    for k in range(2):  # the same view twice: the second is tracked, then fused with its pose's covariance
        session.add_frame(dataclasses.replace(first, seq=k, timestamp=k / 30))


def _warm_planning() -> None:
    """The seen-empty layers' and the planner's kernels, as a session's next views and regions run them."""
    from fusion import low_confidence_regions
    from ingest import open_source
    from service.pipeline import ScanSession
    from service.planning import plan_next_views, region_views
    from service.settings import PlannerSettings

    options = PlannerSettings().model_dump()
    session = ScanSession(voxel_size=0.02, seen_voxel_cells=2)
    for frame in open_source("synthetic", frames=2, width=64, height=48, focal_px=60.0, fps=1.0):
        session.add_frame(frame)
    snapshot = session.snapshot()
    plan_next_views(session, snapshot, k=2, options=options)
    plan_next_views(session, session.cloud.surface(), k=1, options=options)  # what GET next_views reads
    region_views(session, snapshot, low_confidence_regions(snapshot), options=options, standoff_m=0.5)


def main() -> int:
    seconds = warm_up()
    sys.stdout.write(f"scanfuse: compiled the numerical kernels ({seconds:.0f} s; cached for later runs)\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
