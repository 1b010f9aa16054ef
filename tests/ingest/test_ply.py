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
        (
            b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
            b"property float x\nproperty float z\nend_header\n" + bytes(16),
            "vertex property 'x' is declared twice",
        ),
        (b"", "not a PLY file"),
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


def test_header_is_found_past_the_first_block_and_without_a_final_newline(tmp_path: Path) -> None:
    """A header longer than one read (64 KiB of comments) and one that ends the file right after end_header."""
    comments = "".join(f"comment {'c' * 70} {i}\n" for i in range(1200))  # ~90 KB
    head = "format ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
    (tmp_path / "long.ply").write_text(f"ply\n{comments}{head}end_header\n1 2 3\n")
    assert read_ply_points(tmp_path / "long.ply").tolist() == [[1.0, 2.0, 3.0]]
    (tmp_path / "empty.ply").write_text(f"ply\n{head.replace('vertex 1', 'vertex 0')}end_header")
    assert read_ply_points(tmp_path / "empty.ply").shape == (0, 3)


def test_binary_columns_of_every_type_and_both_byte_orders(tmp_path: Path, rng: np.random.Generator) -> None:
    """More rows than one conversion block, every PLY type, little- and big-endian, at an odd header length."""
    types = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4", "double": "f8"}
    n = 40_000
    for order, fmt in (("<", "binary_little_endian"), (">", "binary_big_endian")):
        record = np.dtype([(a, order + "f4") for a in "xyz"] + [(f"v_{t}", order + c) for t, c in types.items()])
        rows = np.zeros(n, dtype=record)
        for name in record.names:
            info = np.iinfo(record[name]) if record[name].kind in "iu" else None
            rows[name] = rng.integers(info.min, info.max, n, endpoint=True) if info else rng.normal(size=n)
        header = f"ply\nformat {fmt} 1.0\ncomment odd\nelement vertex {n}\n"
        header += "".join(f"property float {a}\n" for a in "xyz")
        header += "".join(f"property {t} v_{t}\n" for t in types) + "end_header\n"
        (tmp_path / "t.ply").write_bytes(header.encode("ascii") + rows.tobytes())
        columns = read_ply_vertices(tmp_path / "t.ply")
        assert list(columns) == list(record.names)
        for name in record.names:
            assert columns[name].dtype == np.float64 and np.array_equal(columns[name], rows[name].astype(np.float64))
