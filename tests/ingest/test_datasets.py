"""The dataset source on real public data (../shared/data, see its PROVENANCE.md) and on broken copies of it."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ingest import DatasetError, DepthFrame, PointSetFrame, frame_to_points, open_source
from ingest.datasets.seven_scenes import SevenScenesFrames
from ingest.datasets.stanford import VIEW_DIRECTION, StanfordScans
from ingest.datasets.tum import PRIMESENSE_DEFAULT_INTRINSICS, TUM_INTRINSICS, TumFrames
from ingest.images import depth_units_to_metres, metres_to_depth_units, read_depth_png
from ingest.ply import read_ply_points

SEVEN = "7scenes-redkitchen-subset"
BUNNY = "stanford-bunny-scans"
TUM_PNG = "tum-rgbd-single-frame/TUM_depth.png"
TUM_TIME = "1305031102.175304"
# Vertex counts of the ten bunny scans (PROVENANCE.md, section 1).
BUNNY_VERTICES = {
    "bun000.ply": 40256, "bun045.ply": 40097, "bun090.ply": 30379, "bun180.ply": 40251, "bun270.ply": 31701,
    "bun315.ply": 35336, "chin.ply": 37738, "ear_back.ply": 32193, "top2.ply": 38298, "top3.ply": 36023,
}  # fmt: skip


def raw_png(path: Path) -> np.ndarray:
    """Pixels as Pillow decodes them, independently of read_depth_png."""
    with Image.open(path) as image:
        return np.asarray(image).astype(np.int64)


def copy_seven_scenes(shared: Path, target: Path, numbers: list[int], *, poses: bool = True) -> Path:
    target.mkdir(exist_ok=True)
    shutil.copy(shared / SEVEN / "camera-intrinsics.txt", target)
    for n in numbers:
        shutil.copy(shared / SEVEN / f"frame-{n:06d}.depth.png", target)
        if poses:
            shutil.copy(shared / SEVEN / f"frame-{n:06d}.pose.txt", target)
    return target


# ------------------------------------------------------------------------------------------------ 7-Scenes


@pytest.mark.shared_data
def test_seven_scenes_first_frames(shared_data: Path) -> None:
    frames = open_source("dataset", path=shared_data / SEVEN, limit=3)
    assert isinstance(frames, SevenScenesFrames)
    assert frames.frame_numbers == [0, 1, 2]
    read = list(frames)
    assert [f.seq for f in read] == [0, 1, 2]
    for frame in read:
        assert isinstance(frame, DepthFrame)
        assert frame.shape == (480, 640)
        assert frame.depth.dtype == np.float32
        assert frame.K[0, 0] == 585 and frame.K[1, 1] == 585 and (frame.K[0, 2], frame.K[1, 2]) == (320, 240)
        assert frame.timestamp == pytest.approx(frame.seq / 30.0)
        assert frame.sensor_id == "7scenes-kinect" and frame.noise.kind == "structured_light"
        raw = raw_png(shared_data / SEVEN / f"frame-{frame.seq:06d}.depth.png")
        valid = (raw > 0) & (raw < 65535)
        np.testing.assert_allclose(frame.depth[valid], raw[valid] / 1000.0, rtol=1e-7)
        assert 1.191 <= float(np.median(frame.depth[valid])) <= 2.451  # metres, not millimetres
        expected_pose = np.loadtxt(shared_data / SEVEN / f"frame-{frame.seq:06d}.pose.txt")
        assert frame.pose is not None and np.array_equal(frame.pose, expected_pose)
        points = frame_to_points(frame)
        assert points.dropped.zero == np.count_nonzero(raw == 0) > 0
        assert points.dropped.saturated == np.count_nonzero(raw == 65535)
        assert len(points) == np.count_nonzero(valid)


@pytest.mark.shared_data
def test_seven_scenes_zero_and_saturated_pixels(shared_data: Path, tmp_path: Path) -> None:
    # Frames 0-20 have no 65535 pixels; frame 860 has 3577 of them (and 62523 zeros).
    folder = copy_seven_scenes(shared_data, tmp_path / "kitchen", [860])
    (frame,) = list(open_source("dataset", path=folder))
    assert isinstance(frame, DepthFrame)
    raw = raw_png(folder / "frame-000860.depth.png")
    zero, saturated = raw == 0, raw == 65535
    assert np.count_nonzero(saturated) == 3577 and np.count_nonzero(zero) == 62523
    assert np.all(frame.depth[zero] == 0.0) and np.all(np.isposinf(frame.depth[saturated]))
    assert np.isfinite(frame.depth[~saturated]).all()
    assert frame.seq == 860 and frame.timestamp == pytest.approx(860 / 30.0)
    dropped = frame_to_points(frame).dropped
    assert (dropped.zero, dropped.saturated, dropped.out_of_range) == (62523, 3577, 0)


@pytest.mark.shared_data
def test_seven_scenes_world_points_of_different_frames_overlap(shared_data: Path) -> None:
    consecutive = list(SevenScenesFrames(shared_data / SEVEN, limit=2))
    a, b = (frame_to_points(f, stride=2).points for f in consecutive)
    distance, _ = cKDTree(a).query(b[::7])
    assert np.median(distance) < 0.02
    # Frames 0 and 50 are 17 cm apart: only the poses bring their points together.
    apart = SevenScenesFrames(shared_data / SEVEN, every=23, limit=2)
    assert apart.frame_numbers == [0, 50]
    f0, f50 = list(apart)
    a, b = (frame_to_points(f, stride=2).points for f in (f0, f50))
    distance, _ = cKDTree(a).query(b[::7])
    assert np.median(distance) < 0.02
    # In camera coordinates (pose ignored) the same two clouds are several centimetres apart.
    cam = [DepthFrame(f.depth, f.K, None, f.timestamp, f.seq, f.sensor_id, f.noise) for f in (f0, f50)]
    a, b = (frame_to_points(f, stride=2).points for f in cam)
    distance, _ = cKDTree(a).query(b[::7])
    assert np.median(distance) > 0.04


# ------------------------------------------------------------------------------------------------- TUM


def make_tum(shared: Path, folder: Path, groundtruth: str | None, extra_times: tuple[str, ...] = ()) -> Path:
    (folder / "depth").mkdir(parents=True)
    for stamp in (TUM_TIME, *extra_times):
        shutil.copy(shared / TUM_PNG, folder / "depth" / f"{stamp}.png")
    if groundtruth is not None:
        (folder / "groundtruth.txt").write_text(groundtruth)
    return folder


GROUNDTRUTH = (
    "# ground truth trajectory\n"
    "# timestamp tx ty tz qx qy qz qw\n"
    "1305031102.1600 1.0 2.0 3.0 0 0 0 1\n"
    "1305031102.1753 1.3405 0.6266 1.6575 0.6574 0.6126 -0.2949 -0.3248\n"
    "1305031102.1900 9.0 9.0 9.0 0 0 0 1\n"
)


@pytest.mark.shared_data
def test_tum_layout_from_the_real_frame(shared_data: Path, tmp_path: Path) -> None:
    folder = make_tum(shared_data, tmp_path / "tum", GROUNDTRUTH)
    frames = open_source("dataset", path=folder)
    assert isinstance(frames, TumFrames) and frames.skipped_without_pose == 0
    (frame,) = list(frames)
    raw = raw_png(shared_data / TUM_PNG)
    assert frame.shape == (480, 640) and frame.sensor_id == "tum-kinect"
    v, u = 240, 320
    assert raw[v, u] > 0 and frame.depth[v, u] == np.float32(raw[v, u] / 5000.0)
    valid = raw > 0
    assert np.median(frame.depth[valid]) == pytest.approx(2.415, abs=0.005)  # PROVENANCE: median 2.415 m
    assert np.count_nonzero(frame.depth == 0) == np.count_nonzero(raw == 0)
    assert frame.timestamp == float(TUM_TIME) and frame.seq == 0
    q = [0.6574, 0.6126, -0.2949, -0.3248]
    assert frame.pose is not None
    np.testing.assert_allclose(frame.pose[:3, :3], Rotation.from_quat(q).as_matrix(), atol=1e-12)
    np.testing.assert_array_equal(frame.pose[:3, 3], [1.3405, 0.6266, 1.6575])
    fx, fy, cx, cy = PRIMESENSE_DEFAULT_INTRINSICS
    np.testing.assert_array_equal(frame.K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    # The same folder as a freiburg1 sequence takes TUM's fr1 calibration; an explicit one wins over both.
    fr1 = folder.rename(tmp_path / "rgbd_dataset_freiburg1_xyz")
    assert TumFrames(fr1).intrinsics == TUM_INTRINSICS["freiburg1"] == (517.3, 516.5, 318.6, 255.3)
    assert TumFrames(fr1, intrinsics=(500, 501, 320, 240)).K[1, 1] == 501


@pytest.mark.shared_data
def test_tum_frame_without_pose_in_window_is_skipped(shared_data: Path, tmp_path: Path) -> None:
    # 1305031103.0 is 0.81 s from the last pose: outside the 0.02 s window.
    folder = make_tum(shared_data, tmp_path / "tum", GROUNDTRUTH, extra_times=("1305031103.0",))
    frames = open_source("dataset", path=folder, layout="tum")
    assert frames.skipped_without_pose == 1  # type: ignore[attr-defined]
    assert [f.timestamp for f in frames] == [float(TUM_TIME)]
    # A 1 s window reaches the pose at ...02.19 for the second frame.
    wide = TumFrames(folder, max_time_difference=1.0)
    assert wide.skipped_without_pose == 0 and len(wide) == 2
    assert [f.pose[0, 3] for f in wide if f.pose is not None] == [1.3405, 9.0]


@pytest.mark.shared_data
def test_tum_without_groundtruth_and_with_depth_list(shared_data: Path, tmp_path: Path) -> None:
    folder = make_tum(shared_data, tmp_path / "tum", None, extra_times=("1305031101.5",))
    (folder / "depth.txt").write_text(f"# depth maps\n# timestamp filename\n{TUM_TIME} depth/{TUM_TIME}.png\n")
    frames = TumFrames(folder)
    assert frames.timestamps == [float(TUM_TIME)]  # depth.txt wins over listing depth/
    assert [f.pose for f in frames] == [None]
    (folder / "depth.txt").unlink()
    assert TumFrames(folder).timestamps == [1305031101.5, float(TUM_TIME)]


@pytest.mark.shared_data
def test_tum_malformed_groundtruth_names_the_line(shared_data: Path, tmp_path: Path) -> None:
    bad = GROUNDTRUTH.replace("1305031102.1900 9.0 9.0 9.0 0 0 0 1", "1305031102.1900 9.0 9.0 0 0 0 1")
    folder = make_tum(shared_data, tmp_path / "tum", bad)
    with pytest.raises(DatasetError, match=r"groundtruth\.txt, line 5: expected 8 numbers"):
        open_source("dataset", path=folder)
    (folder / "groundtruth.txt").write_text(GROUNDTRUTH.replace("1.3405", "1.3x05"))
    with pytest.raises(DatasetError, match=r"groundtruth\.txt, line 4: not a number"):
        TumFrames(folder)


# --------------------------------------------------------------------------------------------- Stanford


@pytest.mark.shared_data
def test_stanford_all_scans_load(shared_data: Path) -> None:
    frames = open_source("dataset", path=shared_data / BUNNY / "data")
    assert isinstance(frames, StanfordScans)
    counts = {name: len(frame.points) for name, frame in zip(frames.names, frames, strict=True)}
    assert counts == BUNNY_VERTICES
    first = next(iter(frames))
    assert isinstance(first, PointSetFrame) and first.sensor_id == "stanford-cyberware"
    assert first.pose is not None and np.array_equal(first.pose, np.eye(4))  # bun000: identity
    # The folder above data/ is found too.
    assert open_source("dataset", path=shared_data / BUNNY).names == frames.names  # type: ignore[attr-defined]


def bun045(shared: Path, scans: StanfordScans | None = None) -> PointSetFrame:
    scans = scans or StanfordScans(shared / BUNNY / "data")
    frame = list(scans)[scans.names.index("bun045.ply")]
    assert isinstance(frame, PointSetFrame) and frame.pose is not None
    return frame


@pytest.mark.shared_data
def test_stanford_poses_align_scans_with_the_reconstruction(shared_data: Path) -> None:
    frame = bun045(shared_data)
    reference = cKDTree(read_ply_points(shared_data / BUNNY / "reconstruction" / "bun_zipper.ply"))
    assert frame.pose is not None
    rotation, translation = frame.pose[:3, :3], frame.pose[:3, 3]
    sample = frame.points[::10]
    distance, _ = reference.query(sample @ rotation.T + translation)
    assert np.median(distance) < 0.0015
    # R(q) instead of R(q)^T (the other convention) puts bun045 centimetres off.
    distance, _ = reference.query(sample @ rotation + translation)
    assert np.median(distance) > 0.005
    world = frame_to_points(frame)
    assert world.in_world and np.allclose(world.points[::10], sample @ rotation.T + translation)


@pytest.mark.shared_data
def test_stanford_view_directions_face_the_scanner(shared_data: Path) -> None:
    frame = bun045(shared_data)
    assert frame.pose is not None
    assert np.array_equal(frame.view_directions, np.tile(VIEW_DIRECTION, (len(frame.points), 1)))
    np.testing.assert_allclose(np.linalg.norm(frame.view_directions, axis=1), 1.0)
    # The reference surface in this scan's frame; along each ray (columns of 2 mm) the scanner sees the
    # surface nearest to it, i.e. the smallest distance along the view direction.
    mesh = read_ply_points(shared_data / BUNNY / "reconstruction" / "bun_zipper.ply")
    rotation, translation = frame.pose[:3, :3], frame.pose[:3, 3]
    mesh = (mesh - translation) @ rotation  # world -> scanner
    direction = np.array(VIEW_DIRECTION)
    cell = 0.002
    keys, inverse = np.unique(np.floor(mesh[:, :2] / cell).astype(np.int64), axis=0, return_inverse=True)
    along = mesh @ direction
    nearest = np.full(len(keys), np.inf)
    farthest = np.full(len(keys), -np.inf)
    np.minimum.at(nearest, inverse, along)
    np.maximum.at(farthest, inverse, along)
    lookup = {tuple(k): i for i, k in enumerate(keys.tolist())}
    points = frame.points[::4]
    cells = [lookup.get(tuple(k), -1) for k in np.floor(points[:, :2] / cell).astype(np.int64).tolist()]
    index = np.array(cells)
    deep = index >= 0
    deep[deep] = farthest[index[deep]] - nearest[index[deep]] > 0.01
    seen = points[deep] @ direction
    near_front = np.mean(np.abs(seen - nearest[index[deep]]) < 0.002)
    near_back = np.mean(np.abs(seen - farthest[index[deep]]) < 0.002)
    assert deep.sum() > 5000
    assert near_front > 0.8 and near_back < 0.02


@pytest.mark.shared_data
def test_stanford_covariances_have_the_laser_sigmas(shared_data: Path) -> None:
    folder = shared_data / BUNNY / "data"
    for sigma_axial, sigma_lateral, scans in [
        (0.0002, 0.00025, StanfordScans(folder)),  # the defaults
        (0.0001, 0.0003, StanfordScans(folder, sigma_axial_m=0.0001, sigma_lateral_m=0.0003)),
    ]:
        frame = bun045(shared_data, scans)
        assert frame.pose is not None
        cov = frame_to_points(frame).covariances[::97]
        # Symmetric to rounding (ray_aligned_covariances forms r_i (r_j e) and r_j (r_i e) separately).
        np.testing.assert_allclose(cov, np.swapaxes(cov, 1, 2), rtol=1e-12, atol=1e-24)
        values, vectors = np.linalg.eigh(cov)
        expected = np.sort([sigma_axial**2, sigma_lateral**2, sigma_lateral**2])
        np.testing.assert_allclose(values, np.broadcast_to(expected, values.shape), rtol=1e-9, atol=1e-18)
        assert (values > 0).all()
        # The axial axis is the view direction rotated into the world frame.
        axial = vectors[:, :, int(np.argmin(np.abs(expected - sigma_axial**2)))]
        ray = frame.pose[:3, :3] @ np.array(VIEW_DIRECTION)
        np.testing.assert_allclose(np.abs(axial @ ray), 1.0, atol=1e-9)


# ------------------------------------------------------------------------------------------- bad input


def test_depth_units_to_metres() -> None:
    raw = np.array([[0, 1, 1000], [5000, 65534, 65535]], dtype=np.uint16)
    metres = depth_units_to_metres(raw, metres_per_unit=0.001)
    assert metres.dtype == np.float32
    np.testing.assert_array_equal(metres, np.array([[0, 0.001, 1], [5, 65.534, np.inf]], dtype=np.float32))
    with pytest.raises(ValueError, match="uint16"):
        depth_units_to_metres(raw.astype(np.int32), metres_per_unit=0.001)
    with pytest.raises(ValueError, match="metres_per_unit"):
        depth_units_to_metres(raw, metres_per_unit=0.0)


def test_metres_to_depth_units_inverts_every_code_and_maps_invalid_depths() -> None:
    codes = np.arange(65536, dtype=np.uint16).reshape(256, 256)
    for unit in (0.001, 1 / 5000):  # millimetre PNGs (and the journal), TUM RGB-D
        back = metres_to_depth_units(depth_units_to_metres(codes, metres_per_unit=unit), metres_per_unit=unit)
        assert back.dtype == np.uint16 and np.array_equal(back, codes), unit
    # halves go to even (0.5 -> 0, 1.5 -> 2, 2.5 -> 2); invalid and out-of-range depths as documented
    depth = np.array([[0.25, 0.75, 1.25, 0.0, np.nan], [-1.0, np.inf, -np.inf, 32767.75, 1e30]], dtype=np.float32)
    expected = np.array([[0, 2, 2, 0, 0], [0, 65535, 65535, 65535, 65535]], dtype=np.uint16)
    assert np.array_equal(metres_to_depth_units(depth, metres_per_unit=0.5), expected)
    assert np.array_equal(metres_to_depth_units(depth[:, ::2], metres_per_unit=0.5), expected[:, ::2])  # a view
    with pytest.raises(ValueError, match="float32"):
        metres_to_depth_units(depth.astype(np.float64), metres_per_unit=0.5)
    with pytest.raises(ValueError, match="metres_per_unit"):
        metres_to_depth_units(depth, metres_per_unit=-1.0)


@pytest.mark.shared_data
def test_corrupt_and_truncated_png(shared_data: Path, tmp_path: Path) -> None:
    folder = copy_seven_scenes(shared_data, tmp_path / "kitchen", [0])
    png = folder / "frame-000000.depth.png"
    good = png.read_bytes()
    png.write_bytes(b"this is not a PNG at all" * 10)
    frames = open_source("dataset", path=folder)  # depth is read lazily
    with pytest.raises(DatasetError, match=r"frame-000000\.depth\.png: not an image"):
        list(frames)
    png.write_bytes(good[: len(good) // 2])
    with pytest.raises(DatasetError, match=r"frame-000000\.depth\.png: cannot decode"):
        read_depth_png(png)
    with pytest.raises(DatasetError, match="does not exist"):
        read_depth_png(folder / "missing.png")


@pytest.mark.shared_data
def test_eight_bit_and_colour_png_are_rejected(shared_data: Path, tmp_path: Path) -> None:
    folder = copy_seven_scenes(shared_data, tmp_path / "kitchen", [0])
    png = folder / "frame-000000.depth.png"
    eight_bit = (raw_png(png) // 16).clip(0, 255).astype(np.uint8)
    Image.fromarray(eight_bit).save(png)
    with pytest.raises(DatasetError, match=r"frame-000000\.depth\.png: not a 16-bit single-channel.*'L'"):
        list(SevenScenesFrames(folder))
    with pytest.raises(DatasetError, match=r"TUM_color\.png: not a 16-bit single-channel.*'RGB'"):
        read_depth_png(shared_data / "tum-rgbd-single-frame" / "TUM_color.png")
    assert read_depth_png(shared_data / TUM_PNG).dtype == np.uint16


@pytest.mark.shared_data
def test_missing_and_malformed_pose_files(shared_data: Path, tmp_path: Path) -> None:
    folder = copy_seven_scenes(shared_data, tmp_path / "kitchen", [0, 1])
    (folder / "frame-000001.pose.txt").unlink()
    with pytest.raises(DatasetError, match=r"frame-000001\.pose\.txt: pose file does not exist"):
        open_source("dataset", path=folder)  # before the first frame
    assert SevenScenesFrames(folder, limit=1).frame_numbers == [0]
    (folder / "frame-000001.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(DatasetError, match=r"frame-000001\.pose\.txt: malformed pose: expected 4 rows"):
        SevenScenesFrames(folder)
    (folder / "frame-000001.pose.txt").write_text("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(DatasetError, match=r"frame-000001\.pose\.txt: .*not a rotation"):
        SevenScenesFrames(folder)


@pytest.mark.shared_data
@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("585 0 320\n0 585\n0 0 1\n", "expected 3 rows of 3 numbers"),
        ("585 0 320\n0 585 two-forty\n0 0 1\n", "malformed camera intrinsics"),
        ("585 0 320\n0 585 240\n0 0 0\n", "not a pinhole intrinsic matrix"),
    ],
)
def test_malformed_intrinsics(shared_data: Path, tmp_path: Path, text: str, message: str) -> None:
    folder = copy_seven_scenes(shared_data, tmp_path / "kitchen", [0])
    (folder / "camera-intrinsics.txt").write_text(text)
    with pytest.raises(DatasetError, match=rf"camera-intrinsics\.txt: .*{message}"):
        open_source("dataset", path=folder)


def test_unknown_layout_and_missing_folder(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("nothing here")
    with pytest.raises(DatasetError, match=r"unknown dataset layout; looked for .*camera-intrinsics\.txt.*depth\.txt"):
        open_source("dataset", path=tmp_path)
    with pytest.raises(DatasetError, match=r"\.conf"):
        open_source("dataset", path=tmp_path)
    with pytest.raises(DatasetError, match="does not exist"):
        open_source("dataset", path=tmp_path / "absent")
    with pytest.raises(DatasetError, match="not a folder"):
        open_source("dataset", path=tmp_path / "notes.txt")
    with pytest.raises(DatasetError, match="unknown dataset layout 'kitti'"):
        open_source("dataset", path=tmp_path, layout="kitti")
    with pytest.raises(DatasetError, match=r"camera-intrinsics\.txt: camera intrinsics file does not exist"):
        open_source("dataset", path=tmp_path, layout="seven_scenes")
    (tmp_path / "camera-intrinsics.txt").write_text("585 0 320\n0 585 240\n0 0 1\n")
    with pytest.raises(DatasetError, match=r"no frame-\*\.depth\.png files"):
        open_source("dataset", path=tmp_path, layout="seven_scenes")
    with pytest.raises(ValueError, match=r"source 'dataset'.*unexpected keyword"):
        open_source("dataset", path=tmp_path, layout="tum", stride=2)


@pytest.mark.shared_data
def test_conf_naming_a_missing_scan(shared_data: Path, tmp_path: Path) -> None:
    shutil.copy(shared_data / BUNNY / "data" / "bun.conf", tmp_path)
    shutil.copy(shared_data / BUNNY / "data" / "bun000.ply", tmp_path)
    with pytest.raises(DatasetError, match=r"bun\.conf, line 3: names 'bun045\.ply', but .* does not exist"):
        open_source("dataset", path=tmp_path)
    (tmp_path / "bun.conf").write_text("camera 0 0 0 0 0 0 1\nbmesh bun000.ply 0 0 0 0 0 0 1\n")
    (scan,) = list(open_source("dataset", path=tmp_path, layout="stanford"))
    assert len(scan.points) == BUNNY_VERTICES["bun000.ply"]  # type: ignore[union-attr]
    (tmp_path / "bun.conf").write_text("bmesh bun000.ply 0 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match=r"bun\.conf, line 1: expected 'bmesh <file>"):
        StanfordScans(tmp_path)
