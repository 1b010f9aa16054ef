from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ingest.ply import PlyError, read_ply_points, read_ply_vertices, write_ply_points
from ingest.sample_data import sample_path


def test_round_trip_ascii(tmp_path: Path, rng: np.random.Generator) -> None:
    pts = rng.normal(size=(100, 3)).astype(np.float32).astype(np.float64)
    write_ply_points(tmp_path / "a.ply", pts, comment="test")
    assert np.array_equal(read_ply_points(tmp_path / "a.ply"), pts)


def test_binary_little_endian(tmp_path: Path, rng: np.random.Generator) -> None:
    pts = rng.normal(size=(7, 3)).astype("<f4")
    header = b"ply\nformat binary_little_endian 1.0\nelement vertex 7\nproperty float x\nproperty float y\n"
    header += b"property float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n"
    (tmp_path / "b.ply").write_bytes(header + pts.tobytes())
    assert np.array_equal(read_ply_points(tmp_path / "b.ply"), pts.astype(np.float64))


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"not a ply", "not a PLY file"),
        (
            b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
            b"end_header\n1 2 3\n4 5 6\n",
            "declares 3 vertices but the file has 2",
        ),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n",
            "no 'z' property",
        ),
        (
            b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
            b"property float z\nend_header\n\x00\x00",
            "truncated",
        ),
        (b"ply\nformat ascii 1.0\nelement face 1\nend_header\n", "first element must be 'vertex'"),
        (b"ply\nformat weird 1.0\nelement vertex 0\nend_header\n", "unknown PLY format"),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
            b"end_header\n1 two 3\n",
            "malformed vertex data",
        ),
    ],
)
def test_bad_ply_files_raise_ply_error(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / "bad.ply"
    path.write_bytes(content)
    with pytest.raises(PlyError, match=message):
        read_ply_vertices(path)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(PlyError, match="cannot read"):
        read_ply_points(tmp_path / "nope.ply")


def test_shipped_bunny_sample_is_every_20th_vertex_of_the_real_scan(shared_data: Path) -> None:
    full = read_ply_points(shared_data / "stanford-bunny-scans" / "data" / "bun000.ply")
    sample = read_ply_points(sample_path("bunny/bun000-every20th.ply"))
    assert full.shape == (40256, 3)
    assert np.array_equal(sample, full[::20])


def test_shipped_sample_reads_without_shared_data() -> None:
    pts = read_ply_points(sample_path("bunny/bun000-every20th.ply"))
    assert pts.shape == (2013, 3)
    assert np.ptp(pts, axis=0).max() == pytest.approx(0.155, abs=0.01)  # the bunny is ~15 cm across
