from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ingest.ply import (
    CLOUD_PROPERTIES,
    PlyError,
    read_cloud_ply,
    read_ply_mesh,
    write_cloud_ply,
    write_ply_points,
    write_snapshot_ply,
)
from tests.utils.geometry import random_rotation


def _cloud(rng: np.random.Generator, n: int = 50) -> dict[str, np.ndarray]:
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    rotations = np.stack([random_rotation(rng, 3) for _ in range(n)])
    # Ray-aligned and rank-deficient in places (a zero eigenvalue), as a degenerate fused cell can be.
    sigmas = np.abs(rng.normal(size=(n, 3))) * 1e-3
    sigmas[::7, 0] = 0.0
    covariances = np.einsum("nij,nj,nkj->nik", rotations, sigmas**2, rotations)
    return {
        "points": rng.normal(size=(n, 3)),
        "normals": normals,
        "confidence": rng.random(n),
        "fidelity": rng.random(n) * 100,
        "count": rng.integers(0, 1000, n),
        "covariances": covariances,
    }


def _write_binary(path: Path, names: list[str], values: np.ndarray) -> None:
    """A binary little-endian PLY with float properties ``names`` and rows ``values`` (N, len(names))."""
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(values)}\n"
    header += "".join(f"property float {name}\n" for name in names) + "end_header\n"
    path.write_bytes(header.encode("ascii") + np.asarray(values, dtype="<f4").tobytes())


def test_round_trip(tmp_path: Path, rng: np.random.Generator) -> None:
    cloud = _cloud(rng)
    write_cloud_ply(tmp_path / "c.ply", cloud["points"], comment="round trip", **{k: cloud[k] for k in list(cloud)[1:]})
    back = read_cloud_ply(tmp_path / "c.ply")
    f32 = {k: np.asarray(v, dtype=np.float32).astype(np.float64) for k, v in cloud.items()}
    assert np.array_equal(back.points, f32["points"])
    assert back.normals is not None and np.array_equal(back.normals, f32["normals"])
    assert back.confidence is not None and np.array_equal(back.confidence, f32["confidence"])
    assert back.fidelity is not None and np.array_equal(back.fidelity, f32["fidelity"])
    assert back.count is not None and back.count.dtype == np.int64 and np.array_equal(back.count, cloud["count"])
    assert back.covariances is not None
    assert np.array_equal(back.covariances, back.covariances.transpose(0, 2, 1))
    assert np.allclose(back.covariances, cloud["covariances"], rtol=1e-6, atol=1e-13)
    assert len(back) == 50


def test_layout_is_binary_little_endian_with_the_documented_properties(
    tmp_path: Path, rng: np.random.Generator
) -> None:
    cloud = _cloud(rng, 3)
    write_cloud_ply(tmp_path / "c.ply", cloud["points"], **{k: cloud[k] for k in list(cloud)[1:]})
    data = (tmp_path / "c.ply").read_bytes()
    header = data[: data.index(b"end_header")].decode("ascii").splitlines()
    assert header[1] == "format binary_little_endian 1.0"
    props = [line.split()[1:] for line in header if line.startswith("property")]
    assert [name for _, name in props] == "x y z nx ny nz confidence fidelity count cxx cxy cxz cyy cyz czz".split()
    assert [kind for kind, _ in props] == [kind for _, kind in CLOUD_PROPERTIES]
    assert dict((name, kind) for kind, name in props)["count"] == "int"  # Open3D skips uint properties
    assert len(data) - data.index(b"end_header\n") - len(b"end_header\n") == 3 * (14 * 4 + 4)


def test_snapshot_round_trip(tmp_path: Path, rng: np.random.Generator) -> None:
    import fusion

    cloud = fusion.FusedCloud(0.01)
    points = rng.random((400, 3)) * np.array([0.2, 0.2, 0.01])
    cloud.integrate(points, np.tile(np.diag([1e-6, 1e-6, 4e-6]), (400, 1, 1)))
    snapshot = cloud.snapshot()
    write_snapshot_ply(tmp_path / "s.ply", snapshot)
    back = read_cloud_ply(tmp_path / "s.ply")
    assert np.allclose(back.points, snapshot.positions, atol=1e-7)
    assert back.count is not None and np.array_equal(back.count, snapshot.count)
    assert back.covariances is not None and np.allclose(back.covariances, snapshot.covariances, rtol=1e-6)


def test_plain_xyz_has_no_optional_fields(tmp_path: Path, rng: np.random.Generator) -> None:
    points = rng.normal(size=(20, 3)).astype(np.float32).astype(np.float64)
    write_ply_points(tmp_path / "p.ply", points)
    back = read_cloud_ply(tmp_path / "p.ply")
    assert np.array_equal(back.points, points)
    assert back.normals is None and back.covariances is None
    assert back.confidence is None and back.fidelity is None and back.count is None


def test_partial_covariance_entries_are_named(tmp_path: Path, rng: np.random.Generator) -> None:
    _write_binary(tmp_path / "p.ply", ["x", "y", "z", "cxx", "cyy", "czz"], rng.random((4, 6)))
    with pytest.raises(PlyError, match=r"covariance properties are partly present.*missing cxy cxz cyz"):
        read_cloud_ply(tmp_path / "p.ply")


def test_partial_normals_are_named(tmp_path: Path, rng: np.random.Generator) -> None:
    _write_binary(tmp_path / "p.ply", ["x", "y", "z", "nx", "nz"], rng.random((4, 5)))
    with pytest.raises(PlyError, match="normal properties are partly present: has nx nz, missing ny"):
        read_cloud_ply(tmp_path / "p.ply")


def test_non_psd_covariance_in_a_file(tmp_path: Path) -> None:
    names = ["x", "y", "z", "cxx", "cxy", "cxz", "cyy", "cyz", "czz"]
    rows = np.zeros((3, 9))
    rows[:, 3] = rows[:, 6] = rows[:, 8] = 1e-6
    rows[1, 4] = 2e-6  # |cxy| > sqrt(cxx cyy): eigenvalue -1e-6
    _write_binary(tmp_path / "p.ply", names, rows)
    with pytest.raises(PlyError, match=r"not positive semi-definite at 1 vertex.*first at vertex 1"):
        read_cloud_ply(tmp_path / "p.ply")


@pytest.mark.parametrize(
    ("name", "value", "message"),
    [
        ("confidence", 1.5, "confidence outside"),
        ("confidence", np.nan, "confidence contains NaN"),
        ("fidelity", -1.0, "negative fidelity at vertex 2"),
        ("count", 2.5, "count is not a non-negative integer"),
        ("x", np.inf, "x y z contains NaN or inf at vertex 2"),
    ],
)
def test_bad_values_in_a_file(tmp_path: Path, name: str, value: float, message: str) -> None:
    names = ["x", "y", "z", "confidence", "fidelity", "count"]
    rows = np.full((4, 6), 0.5)
    rows[2, names.index(name)] = value
    _write_binary(tmp_path / "p.ply", names, rows)
    with pytest.raises(PlyError, match=message):
        read_cloud_ply(tmp_path / "p.ply")


def test_writer_validates_before_writing(tmp_path: Path, rng: np.random.Generator) -> None:
    cloud = _cloud(rng, 5)
    fields = {k: cloud[k] for k in list(cloud)[1:]}
    path = tmp_path / "w.ply"
    bad_cov = cloud["covariances"].copy()
    bad_cov[3] = np.diag([1e-6, -1e-6, 1e-6])
    cases = [
        ({"covariances": bad_cov}, "positive semi-definite"),
        ({"covariances": bad_cov[:, :2]}, "covariances must have shape"),
        ({"confidence": cloud["confidence"] + 2}, "confidence must lie in"),
        ({"fidelity": -cloud["fidelity"] - 1}, "fidelity must be >= 0"),
        ({"count": cloud["count"] + 0.5}, "count must hold integers"),
        ({"normals": np.full((5, 3), np.nan)}, "normals contains NaN"),
    ]
    for change, message in cases:
        with pytest.raises(ValueError, match=message):
            write_cloud_ply(path, cloud["points"], **{**fields, **change})
        assert not path.exists()


def test_read_ply_mesh_ascii_and_binary(tmp_path: Path) -> None:
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=np.float32)
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    head = "element vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
    head += "element face 2\nproperty list uchar int vertex_indices\nend_header\n"
    ascii_body = "".join(f"{x} {y} {z}\n" for x, y, z in vertices) + "".join(f"3 {a} {b} {c}\n" for a, b, c in faces)
    (tmp_path / "a.ply").write_text("ply\nformat ascii 1.0\n" + head + ascii_body)
    record = np.dtype([("n", "u1"), ("i", "<i4", (3,))])
    packed = np.array([(3, f) for f in faces], dtype=record)
    (tmp_path / "b.ply").write_bytes(
        ("ply\nformat binary_little_endian 1.0\n" + head).encode() + vertices.astype("<f4").tobytes() + packed.tobytes()
    )
    for name in ("a.ply", "b.ply"):
        v, f = read_ply_mesh(tmp_path / name)
        assert np.array_equal(v, vertices) and np.array_equal(f, faces) and f.dtype == np.int64
    (tmp_path / "q.ply").write_text("ply\nformat ascii 1.0\n" + head + ascii_body.replace("3 1 3 2", "4 1 3 2 0"))
    with pytest.raises(PlyError, match="triangle"):
        read_ply_mesh(tmp_path / "q.ply")
    vertex_lines = "".join(f"{x} {y} {z}\n" for x, y, z in vertices)
    (tmp_path / "n.ply").write_text(
        "ply\nformat ascii 1.0\n" + head.split("element face")[0] + "end_header\n" + vertex_lines
    )
    with pytest.raises(PlyError, match="no 'face' element"):
        read_ply_mesh(tmp_path / "n.ply")


@pytest.mark.shared_data
def test_read_bunny_reference_mesh(shared_data: Path) -> None:
    vertices, faces = read_ply_mesh(shared_data / "stanford-bunny-scans" / "reconstruction" / "bun_zipper.ply")
    assert vertices.shape == (35947, 3) and faces.shape == (69451, 3)
    assert 0.1 < float(np.ptp(vertices, axis=0).max()) < 0.2  # metres: the bunny is ~0.15 m


def test_older_files_with_a_uint32_count_still_read(tmp_path: Path, rng: np.random.Generator) -> None:
    """Before Open3D could read it, count was written as uint32: those cloud.ply files must keep loading."""
    names = [name for name, _ in CLOUD_PROPERTIES]
    record = np.dtype([(name, "<u4" if name == "count" else "<f4") for name in names])
    rows = np.zeros(6, dtype=record)
    rows["x"], rows["cxx"], rows["cyy"], rows["czz"] = rng.random(6), 1e-6, 1e-6, 1e-6
    rows["count"] = [0, 1, 7, 2**31, 2**32 - 2, 2**32 - 1]  # beyond int32, as uint32 allows
    header = "ply\nformat binary_little_endian 1.0\nelement vertex 6\n"
    header += "".join(f"property {'uint' if name == 'count' else 'float'} {name}\n" for name in names) + "end_header\n"
    (tmp_path / "old.ply").write_bytes(header.encode("ascii") + rows.tobytes())
    back = read_cloud_ply(tmp_path / "old.ply")
    assert back.count is not None and back.count.tolist() == [0, 1, 7, 2**31, 2**32 - 2, 2**32 - 1]
    assert np.array_equal(back.points[:, 0], rows["x"].astype(np.float64))


def test_count_is_written_as_int32(tmp_path: Path, rng: np.random.Generator) -> None:
    cloud = _cloud(rng, 2)
    fields = {k: cloud[k] for k in list(cloud)[1:]}
    write_cloud_ply(tmp_path / "c.ply", cloud["points"], **{**fields, "count": [0, 2**31 - 1]})
    back = read_cloud_ply(tmp_path / "c.ply")
    assert back.count is not None and back.count.tolist() == [0, 2**31 - 1]
    with pytest.raises(ValueError, match=r"count must hold integers in \[0, 2\^31\)"):
        write_cloud_ply(tmp_path / "d.ply", cloud["points"], **{**fields, "count": [0, 2**31]})
    assert not (tmp_path / "d.ply").exists()


def test_an_empty_cloud_round_trips(tmp_path: Path) -> None:
    """A session with no cells yet writes a cloud with no vertices; reading it back gives empty fields."""
    none = np.zeros((0, 3))
    write_cloud_ply(
        tmp_path / "e.ply", none, normals=none, confidence=[], fidelity=[], count=[], covariances=np.zeros((0, 3, 3))
    )
    back = read_cloud_ply(tmp_path / "e.ply")
    assert back.points.shape == (0, 3) and back.covariances is not None and back.covariances.shape == (0, 3, 3)
    assert back.count is not None and back.count.shape == (0,)
