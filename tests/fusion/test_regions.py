"""Low-confidence regions: gaps, noisy patches and sparse patches found where they are, stable ids, ranking."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fusion import FusedCloud
from fusion.fused_cloud import CloudSnapshot
from fusion.next_views import look_at
from fusion.regions import Region, low_confidence_regions
from ingest.backprojection import PointSet, frame_to_points, pixel_rays
from ingest.sources import open_source
from ingest.sources.synthetic import add_noise, render
from tests.utils.geometry import random_rotation

RADIUS = 0.2  # the synthetic sphere
VOXEL = 0.01
GAP_AXIS = np.array([1.0, 0.0, 0.0])  # a cap of the sphere around +x is cut out of every frame
GAP_HALF_ANGLE = math.radians(25.0)
NOISE_AXIS = np.array([0.0, 1.0, 0.0])  # a cap around +y gets noisy observations
NOISE_HALF_ANGLE = math.radians(20.0)


@pytest.fixture(scope="module")
def sphere_views() -> list[PointSet]:
    """The sphere seen all round: the synthetic orbit (6 views from above) and 4 views from below, laser noise."""
    source = open_source("synthetic", scene="sphere", frames=6, noise="laser", seed=5)
    frames = list(source)
    first = frames[0]
    x, y = pixel_rays(height=first.shape[0], width=first.shape[1], K=first.K)
    rng = np.random.default_rng(11)
    for k in range(4):
        azimuth, polar = 2 * math.pi * k / 4 + 0.4, math.radians(130.0)
        eye = np.array([math.sin(polar) * math.cos(azimuth), math.sin(polar) * math.sin(azimuth), math.cos(polar)])
        pose = look_at(eye, np.zeros(3))
        depth, incidence = render(source.scene, pose=pose, x_over_z=x, y_over_z=y)
        range_over_z = np.sqrt(1 + x * x + y * y)
        noisy = add_noise(
            depth, incidence, model=source.noise, focal_px=float(first.K[0, 0]), range_over_z=range_over_z, rng=rng
        )
        frames.append(dataclasses.replace(first, depth=noisy.astype(np.float32), pose=pose, seq=6 + k))
    return [frame_to_points(frame) for frame in frames]


def _directions(points: np.ndarray) -> np.ndarray:
    return points / np.linalg.norm(points, axis=1, keepdims=True)


def _integrate(
    cloud: FusedCloud, views: list[PointSet], *, crop_gap: bool = False, noisy: bool = False, noise_m: float = 0.004
) -> None:
    """Fuse the views; crop_gap: leave out the cap around GAP_AXIS; noisy: perturb the cap around NOISE_AXIS by
    ``noise_m`` along the rays."""
    rng = np.random.default_rng(3)
    for view in views:
        points, covariances = view.points.copy(), view.covariances.copy()
        directions = _directions(points)
        if noisy:
            patch = directions @ NOISE_AXIS > math.cos(NOISE_HALF_ANGLE)
            points[patch] += directions[patch] * rng.normal(scale=noise_m, size=(int(patch.sum()), 1))
            covariances[patch] *= 25.0
        keep = directions @ GAP_AXIS < math.cos(GAP_HALF_ANGLE) if crop_gap else np.ones(len(points), bool)
        cloud.integrate(points[keep], covariances[keep], viewpoint=view.viewpoint)


def _angle_to(snapshot: CloudSnapshot, region: Region, axis: np.ndarray) -> np.ndarray:
    """Angles (rad) between the axis and the directions of the region's cells from the sphere's centre."""
    return np.arccos(np.clip(_directions(snapshot.positions[region.cells]) @ axis, -1.0, 1.0))


def test_a_gap_gives_a_sparse_region_around_it_that_scanning_the_gap_removes(sphere_views: list[PointSet]) -> None:
    cloud = FusedCloud(VOXEL)
    _integrate(cloud, sphere_views, crop_gap=True)
    snapshot = cloud.snapshot()
    regions = low_confidence_regions(snapshot, standoff_m=0.4)

    rim_centre = RADIUS * math.cos(GAP_HALF_ANGLE) * GAP_AXIS  # the centre of the gap's rim circle
    assert len(regions) == 1  # the rest of the sphere is seen all round
    (gap,) = regions
    assert gap.kind == "sparse"
    assert np.linalg.norm(gap.centroid - rim_centre) < 0.01
    assert gap.normal @ GAP_AXIS > 0.98  # the surface normal at the gap's centre
    assert np.isclose(np.linalg.norm(gap.normal), 1.0)
    assert np.allclose(gap.next_view_position, gap.centroid + 0.4 * gap.normal)
    assert np.array_equal(gap.next_view_target, gap.centroid)
    # the cells ring the gap: just outside its edge, all the way round
    angles = _angle_to(snapshot, gap, GAP_AXIS)
    assert angles.min() > GAP_HALF_ANGLE - 0.5 * VOXEL / RADIUS
    assert angles.max() < GAP_HALF_ANGLE + 3.5 * VOXEL / RADIUS
    rim_radius = RADIUS * math.sin(GAP_HALF_ANGLE)
    assert np.allclose(gap.bbox_max[1:], rim_radius, atol=2 * VOXEL)
    assert np.allclose(gap.bbox_min[1:], -rim_radius, atol=2 * VOXEL)
    assert gap.mean_confidence > 0.9  # the data there is good, only incomplete
    assert gap.gain == gap.area_m2 > 0

    _integrate(cloud, sphere_views)  # now the gap is scanned too
    after = cloud.snapshot()
    remaining = low_confidence_regions(after, previous=regions)
    assert remaining == []


def test_noise_in_one_area_gives_an_uncertain_region_there_and_none_elsewhere(sphere_views: list[PointSet]) -> None:
    clean = FusedCloud(VOXEL)
    _integrate(clean, sphere_views)
    assert low_confidence_regions(clean.snapshot()) == []

    cloud = FusedCloud(VOXEL)
    # 6 mm along the rays: at the default kernel (1.5 cells) the cap's median confidence is ~0.6 (4 mm: ~0.8)
    _integrate(cloud, sphere_views, noisy=True, noise_m=0.006)
    snapshot = cloud.snapshot()
    regions = low_confidence_regions(snapshot)
    uncertain = [region for region in regions if region.kind == "uncertain"]
    assert len(uncertain) == 1
    (patch,) = uncertain
    assert patch.mean_confidence < 0.7
    assert np.linalg.norm(patch.centroid - RADIUS * NOISE_AXIS) < 0.03
    assert patch.normal @ NOISE_AXIS > 0.95
    # its cells are the noisy cap: their share of it, and nothing of the clean part
    assert _angle_to(snapshot, patch, NOISE_AXIS).max() < NOISE_HALF_ANGLE + 2 * VOXEL / RADIUS
    cap_area = 2 * math.pi * RADIUS**2 * (1 - math.cos(NOISE_HALF_ANGLE))
    assert 0.5 * cap_area < patch.area_m2 < 1.3 * cap_area
    assert np.isclose(patch.gain, patch.area_m2 * (1 - patch.mean_confidence))
    for region in regions:  # noise may scatter cells off the surface (sparse), but only in the noisy cap
        assert _angle_to(snapshot, region, NOISE_AXIS).max() < NOISE_HALF_ANGLE + 3 * VOXEL / RADIUS


def test_ids_persist_while_a_region_persists_and_a_new_region_gets_a_new_id(sphere_views: list[PointSet]) -> None:
    cloud = FusedCloud(VOXEL)
    _integrate(cloud, sphere_views, crop_gap=True)
    first = low_confidence_regions(cloud.snapshot())
    assert [region.id for region in first] == [0]

    _integrate(cloud, sphere_views[:3], crop_gap=True, noisy=True, noise_m=0.01)  # more, and noise around +y
    snapshot = cloud.snapshot()
    second = low_confidence_regions(snapshot, previous=first)
    gap = [region for region in second if region.kind == "sparse" and region.normal @ GAP_AXIS > 0.9]
    noise = [region for region in second if region.kind == "uncertain"]
    assert len(gap) == 1 and len(noise) == 1
    assert gap[0].id == first[0].id
    assert noise[0].id > max(region.id for region in first)
    assert len({region.id for region in second}) == len(second)

    again = low_confidence_regions(snapshot, previous=second)  # deterministic: the same ids for the same regions
    assert [(region.id, region.kind, region.cell_count) for region in again] == [
        (region.id, region.kind, region.cell_count) for region in second
    ]
    fresh = low_confidence_regions(snapshot)  # without history: ids in rank order
    assert [region.id for region in fresh] == list(range(len(fresh)))


def _plane_cloud(
    rotation: np.ndarray,
    *,
    radius: float = 0.2,
    hole: tuple[float, float, float] | None = None,
    voxel: float = VOXEL,
    sparse_square: tuple[float, float, float] | None = None,
    noisy_square: tuple[float, float, float] | None = None,
) -> tuple[FusedCloud, np.ndarray]:
    """A disc of the given radius in a rotated plane, sampled on a 2 mm grid (25 points per 1 cm cell).

    hole: (u, v, r) a circular hole; sparse_square: (u, v, half side) sampled with one point per 5 mm square;
    noisy_square: (u, v, half side) with 5 mm noise along the normal. Returns the cloud and the plane normal."""
    rng = np.random.default_rng(17)
    step = 0.002
    grid = np.arange(-radius, radius + step / 2, step)
    u, v = (a.ravel() for a in np.meshgrid(grid, grid))
    uv = np.c_[u, v] + rng.uniform(-0.4 * step, 0.4 * step, size=(len(u), 2))
    keep = np.hypot(uv[:, 0], uv[:, 1]) <= radius
    if hole is not None:
        keep &= np.hypot(uv[:, 0] - hole[0], uv[:, 1] - hole[1]) > hole[2]
    w = np.zeros(len(uv))
    if sparse_square is not None:
        cu, cv, half = sparse_square
        inside = (np.abs(uv[:, 0] - cu) < half) & (np.abs(uv[:, 1] - cv) < half)
        cell = np.floor(uv / 0.005).astype(np.int64)
        first_in_cell = np.zeros(len(uv), bool)
        first_in_cell[np.unique(cell[:, 0] * 100_003 + cell[:, 1], return_index=True)[1]] = True
        keep &= ~inside | first_in_cell  # one point per 5 mm square: about four per 1 cm cell
    if noisy_square is not None:
        cu, cv, half = noisy_square
        inside = (np.abs(uv[:, 0] - cu) < half) & (np.abs(uv[:, 1] - cv) < half)
        w[inside] = rng.normal(scale=0.005, size=int(inside.sum()))
    local = np.c_[uv, w][keep]
    centre = np.array([0.3, -0.2, 0.5])
    points = local @ rotation.T + centre
    sigma = 0.0003
    covariances = np.broadcast_to(np.eye(3) * sigma**2, (len(points), 3, 3))
    normal = rotation[:, 2]
    cloud = FusedCloud(voxel)
    cloud.integrate(points, covariances, viewpoint=centre + normal)
    return cloud, normal


def _plane_uv(snapshot: CloudSnapshot, rotation: np.ndarray) -> np.ndarray:
    return (snapshot.positions - np.array([0.3, -0.2, 0.5])) @ rotation[:, :2]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_hole_in_a_tilted_plane_is_ringed_and_the_rest_of_the_plane_is_not(seed: int) -> None:
    rotation = random_rotation(np.random.default_rng(seed), 3)
    cloud, normal = _plane_cloud(rotation, hole=(0.05, -0.03, 0.05))
    snapshot = cloud.snapshot()
    regions = low_confidence_regions(snapshot)
    assert [region.kind for region in regions] == ["sparse", "sparse"]  # the outer edge, then the hole
    outer, hole = regions
    assert outer.gain > hole.gain
    hole_uv = _plane_uv(snapshot, rotation)[hole.cells]
    distance = np.hypot(hole_uv[:, 0] - 0.05, hole_uv[:, 1] + 0.03)
    assert distance.min() > 0.05 - 0.5 * VOXEL and distance.max() < 0.05 + 2.5 * VOXEL
    centre = np.array([0.3, -0.2, 0.5]) + rotation[:, :2] @ np.array([0.05, -0.03])
    assert np.linalg.norm(hole.centroid - centre) < 0.6 * VOXEL
    assert abs(hole.normal @ normal) > 0.999
    assert np.allclose(hole.next_view_position, hole.centroid + 0.5 * hole.normal)
    # the whole area between the two rims is clean
    flagged = np.zeros(len(snapshot), bool)
    flagged[outer.cells] = flagged[hole.cells] = True
    uv = _plane_uv(snapshot, rotation)
    between = (np.hypot(uv[:, 0], uv[:, 1]) < 0.2 - 2.5 * VOXEL) & (
        np.hypot(uv[:, 0] - 0.05, uv[:, 1] + 0.03) > 0.05 + 2.5 * VOXEL
    )
    assert between.sum() > 800 and not flagged[between].any()
    # the rim is a band one to two cells wide
    assert 2 * np.pi * 0.05 * 0.5 * VOXEL < hole.area_m2 < 2 * np.pi * 0.05 * 2 * VOXEL


def test_a_sparsely_sampled_patch_is_a_sparse_region_and_a_noisy_patch_an_uncertain_one() -> None:
    rotation = random_rotation(np.random.default_rng(5), 3)
    cloud, normal = _plane_cloud(rotation, sparse_square=(-0.08, 0.0, 0.04), noisy_square=(0.08, 0.02, 0.035))
    snapshot = cloud.snapshot()
    uv = _plane_uv(snapshot, rotation)

    def where(region: Region) -> str:
        cells = uv[region.cells]
        if np.hypot(cells[:, 0], cells[:, 1]).min() > 0.2 - 3 * VOXEL:
            return "edge"
        if (np.abs(cells - [-0.08, 0.0]) < 0.04 + VOXEL).all():
            return "sparse square"
        if (np.abs(cells - [0.08, 0.02]) < 0.035 + VOXEL).all():
            return "noisy square"
        return "elsewhere"

    regions = low_confidence_regions(snapshot, min_count=8)  # the sparse square has ~4 observations per cell
    found = {(region.kind, where(region)) for region in regions}
    assert found == {("sparse", "edge"), ("sparse", "sparse square"), ("uncertain", "noisy square")} | (
        {("sparse", "noisy square")} & found  # noise may scatter a few cells off the plane
    )
    (sparse,) = [region for region in regions if where(region) == "sparse square"]
    (uncertain,) = [region for region in regions if region.kind == "uncertain"]
    assert np.allclose(uv[sparse.cells].mean(axis=0), [-0.08, 0.0], atol=0.5 * VOXEL)
    assert 0.5 * 0.08**2 < sparse.area_m2 < 1.1 * 0.08**2  # less about a cell along its rim: the count is averaged
    assert np.allclose(uv[uncertain.cells].mean(axis=0), [0.08, 0.02], atol=VOXEL)
    assert 0.8 * 0.07**2 < uncertain.area_m2 < 1.3 * 0.07**2
    assert uncertain.mean_confidence < 0.7 < sparse.mean_confidence
    assert abs(uncertain.normal @ normal) > 0.95 and abs(sparse.normal @ normal) > 0.99
    # with the count test off, the sparse square is fine: it is complete, only thinly sampled
    regions = low_confidence_regions(snapshot, min_count=0)
    assert ("sparse", "sparse square") not in {(region.kind, where(region)) for region in regions}


def test_regions_are_ranked_by_expected_gain(sphere_views: list[PointSet]) -> None:
    cloud = FusedCloud(VOXEL)
    _integrate(cloud, sphere_views, crop_gap=True, noisy=True)
    regions = low_confidence_regions(cloud.snapshot())
    assert {region.kind for region in regions} == {"sparse", "uncertain"}
    gains = [region.gain for region in regions]
    assert gains == sorted(gains, reverse=True)
    for region in regions:
        expected = region.area_m2 * (1 - region.mean_confidence) if region.kind == "uncertain" else region.area_m2
        assert np.isclose(region.gain, expected)
        assert region.cell_count == region.point_count == len(region.cells) == len(region.keys) >= 3
        assert np.all(region.bbox_min <= region.centroid) and np.all(region.centroid <= region.bbox_max)
    # min_cells drops the small components
    big = low_confidence_regions(cloud.snapshot(), min_cells=50)
    assert [region.cell_count for region in big] == [region.cell_count for region in regions if region.cell_count >= 50]


def test_ids_follow_the_largest_overlap_and_respect_match_overlap() -> None:
    rotation = random_rotation(np.random.default_rng(1), 3)
    cloud, _ = _plane_cloud(rotation, hole=(0.05, -0.03, 0.05))
    snapshot = cloud.snapshot()
    _, hole = low_confidence_regions(snapshot)  # the outer edge, the hole
    half = len(hole.keys) // 2
    unrelated = np.arange(half, dtype=np.int64) + 12345  # keys of no cell
    # a previous region sharing half of the hole's cells (and as many others): overlap 0.5 of the smaller set
    previous = [dataclasses.replace(hole, id=40, keys=np.concatenate([hole.keys[:half], unrelated]))]
    matched = low_confidence_regions(snapshot, previous=previous, match_overlap=0.45)
    assert [region.id for region in matched] == [41, 40]
    unmatched = low_confidence_regions(snapshot, previous=previous, match_overlap=0.55)
    assert [region.id for region in unmatched] == [41, 42]
    # two previous regions of the kind: the hole takes the id of the one it shares most with
    previous = [dataclasses.replace(hole, id=7, keys=hole.keys[:half]), dataclasses.replace(hole, id=3)]
    assert [region.id for region in low_confidence_regions(snapshot, previous=previous)] == [8, 3]
    # another kind never matches
    previous = [dataclasses.replace(hole, id=5, kind="uncertain")]
    assert [region.id for region in low_confidence_regions(snapshot, previous=previous)] == [6, 7]


def test_isolated_cells_are_sparse_but_too_small_to_be_regions(rng: np.random.Generator) -> None:
    points = rng.uniform(-1.0, 1.0, size=(3000, 3))  # 3000 cells, nearly all alone in their 4x4x4 block
    cloud = FusedCloud(VOXEL)
    cloud.integrate(points, np.broadcast_to(np.eye(3) * 1e-8, (len(points), 3, 3)), viewpoint=np.zeros(3))
    snapshot = cloud.snapshot()
    assert low_confidence_regions(snapshot) == []
    singles = low_confidence_regions(snapshot, min_cells=1)
    assert {region.kind for region in singles} == {"sparse", "uncertain"}  # a lone cell is one-sided, isotropic
    sparse = [region for region in singles if region.kind == "sparse"]
    assert sum(region.cell_count for region in sparse) == len(snapshot)  # every cell, in its own small region


def test_an_empty_snapshot_has_no_regions() -> None:
    snapshot = FusedCloud(VOXEL).snapshot()
    assert low_confidence_regions(snapshot) == []
    rotation = random_rotation(np.random.default_rng(1), 3)
    cloud, _ = _plane_cloud(rotation, radius=0.05)
    assert low_confidence_regions(snapshot, previous=low_confidence_regions(cloud.snapshot())) == []


@pytest.mark.parametrize(
    ("arguments", "name"),
    [
        ({"confidence_threshold": -0.1}, "confidence_threshold"),
        ({"confidence_threshold": 1.5}, "confidence_threshold"),
        ({"confidence_threshold": float("nan")}, "confidence_threshold"),
        ({"confidence_threshold": "high"}, "confidence_threshold"),
        ({"min_count": -1}, "min_count"),
        ({"min_count": 2.5}, "min_count"),
        ({"min_count": True}, "min_count"),
        ({"min_cells": 0}, "min_cells"),
        ({"standoff_m": 0.0}, "standoff_m"),
        ({"standoff_m": -1.0}, "standoff_m"),
        ({"standoff_m": float("inf")}, "standoff_m"),
        ({"match_overlap": 0.0}, "match_overlap"),
        ({"match_overlap": 1.01}, "match_overlap"),
        ({"previous": [1, 2]}, "previous"),
        ({"previous": "regions"}, "previous"),
    ],
)
def test_bad_parameters_raise_value_error_naming_them(arguments: dict[str, object], name: str) -> None:
    rotation = random_rotation(np.random.default_rng(1), 3)
    cloud, _ = _plane_cloud(rotation, radius=0.05)
    with pytest.raises(ValueError, match=name):
        low_confidence_regions(cloud.snapshot(), **arguments)  # type: ignore[arg-type]


def test_a_snapshot_is_required() -> None:
    with pytest.raises(ValueError, match="snapshot"):
        low_confidence_regions(np.zeros((10, 3)))  # type: ignore[arg-type]


def test_a_wide_low_confidence_area_is_cut_into_regions_one_view_can_cover() -> None:
    rng = np.random.default_rng(5)
    xy = np.column_stack([rng.uniform(0.0, 1.5, 200_000), rng.uniform(0.0, 0.2, 200_000)])
    points = np.column_stack([xy, 0.005 + 0.004 * rng.standard_normal(len(xy))])  # noisy everywhere
    cloud = FusedCloud(0.01)
    cloud.integrate(points, np.tile(np.eye(3) * 0.004**2, (len(points), 1, 1)), viewpoint=[0.75, 0.1, 1.0])
    snapshot = cloud.snapshot()
    whole = [r for r in low_confidence_regions(snapshot, max_extent_m=None) if r.kind == "uncertain"]
    tiles = [r for r in low_confidence_regions(snapshot, max_extent_m=0.5) if r.kind == "uncertain"]
    assert max(r.cell_count for r in whole) > 0.5 * len(snapshot)  # one region spanning the strip
    assert len(tiles) >= 3
    assert all(np.all(r.bbox_max - r.bbox_min <= 0.5 + 0.02) for r in tiles)
    with pytest.raises(ValueError, match="max_extent_m"):
        low_confidence_regions(snapshot, max_extent_m=0.0)
