"""``GET /sessions/{id}/next_views`` on a real server: a sphere seen from one side gets views of its other side."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusion.next_views import look_at
from ingest.sources.simulated import SimulatedCamera
from ingest.sources.synthetic import scene
from tests.utils.server import ALPHA, BETA, call, frame_query, png16

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def half_seen(server: str) -> str:
    """A push session holding two views of the synthetic sphere (radius 0.2 m at the origin) from its +x side."""
    status, created = call("POST", f"{server}/sessions", token=ALPHA, body={"source": {"kind": "push"}})
    assert status == 201
    session = created["id"]
    status, answer = call("GET", f"{server}/sessions/{session}/next_views", token=ALPHA)
    assert status == 409 and "no depth frame" in answer["detail"]
    camera = SimulatedCamera(scene("sphere"), seed=2)
    for seq, eye in enumerate(([0.7, 0.1, 0.2], [0.7, -0.1, -0.2])):
        frame = camera.frame(look_at(eye, [0, 0, 0]), seq=seq)
        status, _ = call("POST", f"{server}/sessions/{session}/frames?{frame_query(frame)}", token=ALPHA,
                         body=png16(frame.depth), content_type="image/png")  # fmt: skip
        assert status == 202
    status, _ = call("POST", f"{server}/sessions/{session}/stop", token=ALPHA)
    assert status == 200
    for _ in range(600):
        status, state = call("GET", f"{server}/sessions/{session}", token=ALPHA)
        if state["state"] == "stopped":
            break
    assert state["frames_integrated"] == 2
    return str(session)


def test_the_views_look_at_the_side_never_seen_best_first(server: str, half_seen: str) -> None:
    status, answer = call("GET", f"{server}/sessions/{half_seen}/next_views?k=3", token=ALPHA)
    assert status == 200, answer
    views = answer["views"]
    assert len(views) == 3
    assert views[0]["position"][0] < -0.1  # behind the sphere, seen from +x only
    gains = [v["gain"] for v in views]
    assert gains == sorted(gains, reverse=True) and gains[0] > 0
    for view in views:
        pose = np.array(view["pose"]).reshape(4, 4)
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-6)
        np.testing.assert_allclose(pose[3], [0, 0, 0, 1])
        np.testing.assert_allclose(pose[:3, 3], view["position"], atol=1e-6)
        to_target = np.array(view["target"]) - pose[:3, 3]
        assert np.dot(to_target, pose[:3, 2]) == pytest.approx(np.linalg.norm(to_target), rel=1e-4)  # looks at it
        parts = view["gain_components"]
        assert view["gain"] == pytest.approx((parts["uncertainty"] + parts["frontier"]) * parts["travel_factor"],
                                             rel=1e-3, abs=1e-3)  # fmt: skip
        # travel from the last view's camera
        assert parts["travel_m"] == pytest.approx(math.dist(view["position"], [0.7, -0.1, -0.2]), abs=1e-4)


def test_the_regions_suggest_the_planners_view_of_them(server: str, half_seen: str) -> None:
    status, regions = call("GET", f"{server}/sessions/{half_seen}/regions?limit=8", token=ALPHA)
    assert status == 200 and regions
    tilted = 0
    for region in regions:
        position, target = np.array(region["next_view"]["position"]), np.array(region["next_view"]["target"])
        np.testing.assert_allclose(target, region["centroid"], atol=1e-5)  # it looks at the region
        offset = position - target
        assert np.linalg.norm(offset) == pytest.approx(0.5, abs=1e-4)  # SCANFUSE_REGIONS__STANDOFF_M
        angle = math.degrees(math.acos(np.dot(offset / np.linalg.norm(offset), region["normal"])))
        assert angle == pytest.approx(0.0, abs=0.01) or angle == pytest.approx(30.0, abs=0.01)
        tilted += angle > 1
    # the heuristic's view along the normal is one of the candidates: some regions are better seen at a slant
    assert tilted > 0, regions


def test_bad_requests_name_the_problem(server: str, half_seen: str) -> None:
    for k in ("0", "17", "x"):
        status, answer = call("GET", f"{server}/sessions/{half_seen}/next_views?k={k}", token=ALPHA)
        assert status == 422 and "k" in answer["detail"]
    status, _ = call("GET", f"{server}/sessions/{half_seen}/next_views", token=BETA)
    assert status == 404  # another station's session
    status, _ = call("GET", f"{server}/sessions/nope/next_views", token=ALPHA)
    assert status == 404
    status, _ = call("GET", f"{server}/sessions/{half_seen}/next_views")
    assert status == 401
