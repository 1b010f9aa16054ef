"""TUM trajectories: hand-written files read back as the poses written out by hand; the two readers agree."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ingest.datasets.tum import TumFrames, read_groundtruth
from ingest.errors import DatasetError, RecordingError
from ingest.trajectories import format_tum_trajectory, read_tum_trajectory

HALF = math.sqrt(0.5)
# Out of order, a comment and a blank line, a quaternion of length 2 and one rounded to 4 decimals like TUM's.
TEXT = """# ground truth trajectory
# timestamp tx ty tz qx qy qz qw
20.5 1 2 3 0 0 2 0

10.25 -1 0 0.5 0 0 0.7071 0.7071
15.0 0 0 0 0 0 0 1
"""
Z_HALF_TURN = [[-1, 0, 0], [0, -1, 0], [0, 0, 1]]
Z_QUARTER_TURN = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]


def test_a_hand_written_trajectory_reads_sorted_with_normalised_quaternions() -> None:
    stamps, poses = read_tum_trajectory(TEXT, "groundtruth.txt")
    assert stamps.tolist() == [10.25, 15.0, 20.5]
    assert poses.shape == (3, 4, 4)
    np.testing.assert_allclose(poses[0, :3, :3], Z_QUARTER_TURN, atol=1e-15)
    assert poses[0, :3, 3].tolist() == [-1.0, 0.0, 0.5]
    np.testing.assert_array_equal(poses[1], np.eye(4))
    np.testing.assert_allclose(poses[2, :3, :3], Z_HALF_TURN, atol=1e-15)
    assert poses[2, :3, 3].tolist() == [1.0, 2.0, 3.0]
    assert (poses[:, 3] == [0, 0, 0, 1]).all()


def test_equal_timestamps_keep_the_files_order() -> None:
    stamps, poses = read_tum_trajectory("1 0 0 0 0 0 0 1\n1 5 0 0 0 0 0 1\n0 7 0 0 0 0 0 1\n", "t")
    assert stamps.tolist() == [0.0, 1.0, 1.0] and poses[:, 0, 3].tolist() == [7.0, 0.0, 5.0]


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("1 2 3 4 0 0 1", "line 3: expected 8 numbers 'timestamp tx ty tz qx qy qz qw', got 7"),
        ("1 2 3 x 0 0 0 1", "line 3: not a number in '1 2 3 x 0 0 0 1'"),
        ("1 2 3 inf 0 0 0 1", "line 3: NaN or inf"),
        ("1 2 3 4 0 0 0 0", r"line 3: quaternion \[0.0, 0.0, 0.0, 0.0\] is zero or not finite"),
    ],
)
def test_malformed_lines_are_named_with_the_callers_error(line: str, message: str) -> None:
    text = f"0 0 0 0 0 0 0 1\n# comment\n{line}\n"
    with pytest.raises(RecordingError, match=r"rec/poses\.txt, " + message):
        read_tum_trajectory(text, "rec/poses.txt", error=RecordingError)


def test_format_then_read_gives_the_poses_back(rng: np.random.Generator) -> None:
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[0, :3, :3] = Z_QUARTER_TURN
    poses[1, :3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]  # +90 deg about x
    poses[2, :3, :3] = Z_HALF_TURN
    poses[:, :3, 3] = rng.normal(size=(3, 3))
    text = format_tum_trajectory([0.5, 1.0, 1.5], poses)
    lines = text.splitlines()
    assert lines[0] == "# timestamp tx ty tz qx qy qz qw  (camera to world, written by scanfuse)"
    q = [float(v) for v in lines[1].split()[4:]]
    assert np.allclose(q, [0, 0, HALF, HALF], atol=1e-9) or np.allclose(q, [0, 0, -HALF, -HALF], atol=1e-9)
    stamps, back = read_tum_trajectory(text, "poses.txt")
    assert stamps.tolist() == [0.5, 1.0, 1.5]
    np.testing.assert_allclose(back, poses, atol=1e-8)


def test_the_tum_dataset_reads_its_groundtruth_through_the_same_reader(tmp_path: Path) -> None:
    (tmp_path / "groundtruth.txt").write_text(TEXT)
    times, poses = read_groundtruth(tmp_path / "groundtruth.txt")
    expected_times, expected = read_tum_trajectory(TEXT, "x")
    assert times.tolist() == expected_times.tolist() and np.array_equal(poses, expected)
    (tmp_path / "empty.txt").write_text("# nothing\n")
    with pytest.raises(DatasetError, match=r"empty\.txt: no poses"):
        read_groundtruth(tmp_path / "empty.txt")
    (tmp_path / "groundtruth.txt").write_text(TEXT.replace("0 0 2 0", "0 0 0 0"))
    with pytest.raises(DatasetError, match=r"groundtruth\.txt, line 3: quaternion .* is zero"):
        read_groundtruth(tmp_path / "groundtruth.txt")


def test_tum_frames_take_the_nearest_pose(tmp_path: Path) -> None:
    (tmp_path / "depth").mkdir()
    depth = np.full((48, 64), 5000, dtype=np.uint16)  # 1 m at 5000 units per metre
    for stamp in ("10.26", "20.49"):
        Image.fromarray(depth).save(tmp_path / "depth" / f"{stamp}.png")
    (tmp_path / "groundtruth.txt").write_text(TEXT)
    frames = list(TumFrames(tmp_path, intrinsics=(50.0, 50.0, 32.0, 24.0)))
    assert [f.timestamp for f in frames] == [10.26, 20.49]
    assert frames[0].pose is not None and frames[1].pose is not None
    np.testing.assert_allclose(frames[0].pose[:3, :3], Z_QUARTER_TURN, atol=1e-15)
    assert frames[1].pose[:3, 3].tolist() == [1.0, 2.0, 3.0]
    assert float(frames[0].depth[0, 0]) == 1.0
