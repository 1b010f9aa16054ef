"""A live cycle's regions and best next view planned on one occupancy grid: the same as each query's own."""

from __future__ import annotations

import pytest

from fusion import low_confidence_regions
from fusion.next_views import look_at
from ingest.sources.simulated import SimulatedCamera
from ingest.sources.synthetic import scene
from service.pipeline import ScanSession
from service.planning import plan_next_views, region_views, shared_grid
from service.settings import PlannerSettings


@pytest.fixture(scope="module")
def half_seen() -> ScanSession:
    """The synthetic sphere seen from two views on its +x side, fused as a session fuses pushed frames."""
    camera = SimulatedCamera(scene("sphere"), width=320, height=240, focal_px=250.0, seed=2)
    session = ScanSession(voxel_size=0.01, seen_voxel_cells=4)  # as a server records the space seen empty
    for seq, eye in enumerate(([0.7, 0.1, 0.2], [0.7, -0.1, -0.2])):
        session.add_frame(camera.frame(look_at(eye, [0, 0, 0]), seq=seq))
    return session


def test_one_grid_gives_the_views_each_query_would_plan_on_its_own(half_seen: ScanSession) -> None:
    options = PlannerSettings().model_dump()
    snapshot = half_seen.snapshot()
    grid = shared_grid(half_seen, snapshot, options)
    assert grid is not None
    own = plan_next_views(half_seen, snapshot, k=2, options=options)
    shared = plan_next_views(half_seen, snapshot, k=2, options=options, grid=grid)
    assert [(v.pose.tobytes(), v.gain) for v in shared] == [(v.pose.tobytes(), v.gain) for v in own]
    assert own[0].position[0] < 0  # the side never seen
    regions = low_confidence_regions(snapshot)
    assert regions
    alone = region_views(half_seen, snapshot, regions, options=options, standoff_m=0.5)
    together = region_views(half_seen, snapshot, regions, options=options, standoff_m=0.5, grid=grid)
    assert [r.next_view_position.tobytes() for r in together] == [r.next_view_position.tobytes() for r in alone]


def test_no_shared_grid_where_the_two_queries_would_build_different_ones(half_seen: ScanSession) -> None:
    snapshot = half_seen.snapshot()
    centred = PlannerSettings(center=(0.0, 0.0, 0.0)).model_dump()
    assert shared_grid(half_seen, snapshot, centred) is None  # the regions' views plan without a centre
    assert (
        shared_grid(ScanSession(voxel_size=0.01, seen_voxel_cells=4), snapshot, PlannerSettings().model_dump()) is None
    )  # no camera
