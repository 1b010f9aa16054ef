"""Every PLY scanfuse writes, read back by two other readers: Open3D (its tensor API keeps custom properties;
``read_triangle_mesh`` for meshes) and plyfile, with all their properties.

The files come from the library functions the commands and routes call: ``scanfuse replay`` and ``scanfuse
merge`` (write_snapshot_ply of a replayed or merged cloud), the API's ``/cloud?format=ply`` (write_snapshot_ply
into a BytesIO, every step-th cell), ``scanfuse resample`` and the resample job (write_resampled_cloud,
resample_snapshot), ``scanfuse reconstruct`` and the reconstruct job (reconstruct_points), and the plain x y z
writer. The expected values are the arrays handed to the writer, rounded to float32 (int32 for count).
"""

from __future__ import annotations

import io
import itertools
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
import plyfile  # type: ignore[import-untyped]
import pytest

from ingest.ply import read_cloud_ply, write_cloud_ply, write_ply_mesh, write_ply_points, write_snapshot_ply

CLOUD_NAMES = "x y z nx ny nz confidence fidelity count cxx cxy cxz cyy cyz czz".split()
COVARIANCE_ENTRIES = {"cxx": (0, 0), "cxy": (0, 1), "cxz": (0, 2), "cyy": (1, 1), "cyz": (1, 2), "czz": (2, 2)}


def expected_columns(
    points: Any, *, normals: Any, confidence: Any, fidelity: Any, count: Any, covariances: Any
) -> dict[str, np.ndarray]:
    """The documented cloud layout of the given arrays: float32 columns, count int32."""
    points, normals, covariances = (np.asarray(a, dtype=np.float64) for a in (points, normals, covariances))
    columns = {name: points[:, axis] for axis, name in enumerate("xyz")}
    columns |= {name: normals[:, axis] for axis, name in enumerate(("nx", "ny", "nz"))}
    columns |= {"confidence": np.asarray(confidence), "fidelity": np.asarray(fidelity)}
    columns |= {name: covariances[:, i, j] for name, (i, j) in COVARIANCE_ENTRIES.items()}
    out = {name: np.asarray(values, dtype=np.float64).astype(np.float32) for name, values in columns.items()}
    out["count"] = np.asarray(count).astype(np.int32)
    return out


def snapshot_columns(snapshot: Any, step: int = 1) -> dict[str, np.ndarray]:
    """The expected columns of every ``step``-th cell of a fused cloud (fusion.CloudSnapshot)."""
    rows = slice(None, None, step)
    fields = {name: getattr(snapshot, name)[rows] for name in ("normals", "confidence", "fidelity", "count")}
    return expected_columns(snapshot.positions[rows], covariances=snapshot.covariances[rows], **fields)


def plyfile_columns(source: Path | io.BytesIO) -> dict[str, np.ndarray]:
    """All vertex properties as plyfile reads them (its own dtypes), in file order."""
    vertex = plyfile.PlyData.read(source)["vertex"].data
    return {name: np.asarray(vertex[name]) for name in vertex.dtype.names}


def open3d_columns(path: Path, capfd: pytest.CaptureFixture[str]) -> dict[str, np.ndarray]:
    """Vertex properties as Open3D's tensor reader gives them, under the file's names; fails on a skipped one."""
    cloud = o3d.t.io.read_point_cloud(str(path))
    log = capfd.readouterr()
    assert "skipping" not in log.out + log.err, log.out + log.err  # Open3D drops properties it cannot type
    attributes = {key: cloud.point[key].numpy() for key in cloud.point}
    positions = attributes.pop("positions")
    columns = {name: positions[:, axis] for axis, name in enumerate("xyz")}
    if "normals" in attributes:
        normals = attributes.pop("normals")
        columns |= {name: normals[:, axis] for axis, name in enumerate(("nx", "ny", "nz"))}
    return columns | {key: values[:, 0] for key, values in attributes.items()}


def assert_cloud_file(path: Path, expected: dict[str, np.ndarray], capfd: pytest.CaptureFixture[str]) -> None:
    """plyfile and Open3D both read every documented property of ``path`` with exactly the expected values."""
    by_plyfile = plyfile_columns(path)
    assert list(by_plyfile) == CLOUD_NAMES
    assert {name: values.dtype.str for name, values in by_plyfile.items()} == {
        name: "<i4" if name == "count" else "<f4" for name in CLOUD_NAMES
    }
    by_open3d = open3d_columns(path, capfd)
    assert sorted(by_open3d) == sorted(CLOUD_NAMES)
    assert by_open3d["count"].dtype == np.int32
    for name in CLOUD_NAMES:
        assert np.array_equal(by_plyfile[name], expected[name]), name
        assert np.array_equal(by_open3d[name], expected[name]), name


@pytest.fixture(scope="module")
def replayed() -> Any:
    """The fused cloud of the first 3 frames of the shipped recording, as `scanfuse replay` makes it."""
    from ingest import open_source
    from ingest.sample_data import DEFAULT_RECORDING, sample_path
    from service.pipeline import ScanSession, replay

    session = ScanSession(voxel_size=0.02)
    replay(itertools.islice(open_source("recording", path=sample_path(DEFAULT_RECORDING)), 3), session)
    snapshot = session.snapshot()
    assert len(snapshot) > 1000 and snapshot.count.max() > 1
    return snapshot


def test_cloud_of_random_arrays_to_a_path_and_a_stream(
    tmp_path: Path, rng: np.random.Generator, capfd: pytest.CaptureFixture[str]
) -> None:
    n = 300
    axes = rng.normal(size=(n, 3, 3))
    fields = {
        "normals": rng.normal(size=(n, 3)),
        "confidence": rng.random(n),
        "fidelity": rng.random(n) * 50,
        "count": np.r_[rng.integers(0, 1000, n - 2), 0, 2**31 - 1],  # the int32 range's ends survive
        "covariances": np.einsum("nij,nkj->nik", axes, axes) * 1e-6,
    }
    points = rng.normal(size=(n, 3))
    write_cloud_ply(tmp_path / "c.ply", points, comment="interop\nsecond line", **fields)
    stream = io.BytesIO()
    stream.write(b"prefix")  # the writer starts at the stream's position and leaves the stream open
    write_cloud_ply(stream, points, comment="interop\nsecond line", **fields)
    assert stream.getvalue() == b"prefix" + (tmp_path / "c.ply").read_bytes()
    with open(tmp_path / "f.ply", "wb") as file:  # an open file is a stream too
        write_cloud_ply(file, points, comment="interop\nsecond line", **fields)
    assert (tmp_path / "f.ply").read_bytes() == (tmp_path / "c.ply").read_bytes()
    expected = expected_columns(points, **fields)
    assert_cloud_file(tmp_path / "c.ply", expected, capfd)
    assert plyfile.PlyData.read(tmp_path / "c.ply").comments[:2] == ["interop", "second line"]


def test_replay_cloud(tmp_path: Path, replayed: Any, capfd: pytest.CaptureFixture[str]) -> None:
    write_snapshot_ply(tmp_path / "cloud.ply", replayed)  # what `scanfuse replay` writes as cloud.ply
    assert_cloud_file(tmp_path / "cloud.ply", snapshot_columns(replayed), capfd)


def test_api_cloud_into_a_bytes_buffer(tmp_path: Path, replayed: Any, capfd: pytest.CaptureFixture[str]) -> None:
    """/sessions/{id}/cloud?format=ply: every step-th cell written into memory, no temporary file."""
    buffer = io.BytesIO()
    write_snapshot_ply(buffer, replayed, step=7)
    expected = snapshot_columns(replayed, step=7)
    assert len(expected["x"]) == -(-len(replayed) // 7)
    by_plyfile = plyfile_columns(io.BytesIO(buffer.getvalue()))
    assert all(np.array_equal(by_plyfile[name], expected[name]) for name in CLOUD_NAMES)
    (tmp_path / "api.ply").write_bytes(buffer.getvalue())
    assert_cloud_file(tmp_path / "api.ply", expected, capfd)
    with pytest.raises(ValueError, match="step must be a positive integer"):
        write_snapshot_ply(io.BytesIO(), replayed, step=0)


@pytest.fixture(scope="module")
def merged(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """`scanfuse merge` of the shipped bunny scan with a copy shifted by 1 mm (0.5 mm isotropic noise each)."""
    from fusion.reconstruction import fuse_scans
    from ingest.sample_data import sample_path
    from service.applications import load_scan

    points, covariances = load_scan(sample_path("bunny/bun000-every20th.ply"), voxel=0.005, sigma_mm=0.5)
    shifted = tmp_path_factory.mktemp("merge") / "shifted.ply"
    write_ply_points(shifted, points + np.array([0.001, 0.0, 0.0]))
    snapshot = fuse_scans([(points, covariances), load_scan(shifted, voxel=0.005, sigma_mm=0.5)], voxel_size=0.005)
    assert int(snapshot.count.sum()) == 2 * len(points)
    return snapshot


def test_merge_cloud(tmp_path: Path, merged: Any, capfd: pytest.CaptureFixture[str]) -> None:
    write_snapshot_ply(tmp_path / "merged.ply", merged)  # what `scanfuse merge --out` writes
    assert_cloud_file(tmp_path / "merged.ply", snapshot_columns(merged), capfd)


def test_resampled_clouds(tmp_path: Path, merged: Any, capfd: pytest.CaptureFixture[str]) -> None:
    """The resample job (resample_snapshot) and `scanfuse resample` (read_cloud_ply, resample_points, then
    write_resampled_cloud).

    Down-sampling keeps a subset of the cells: each written point, count, fidelity and covariance is that of a
    cell of the input (matched by float32 position), normals and confidence those of the re-sampled fits."""
    from service.applications import resample_points, resample_snapshot, write_resampled_cloud

    target = len(merged) // 3
    job = tmp_path / "job.ply"
    summary = resample_snapshot(merged, job, target=target, max_variation=None, up=False, scale=1.5)
    job_points, job_fits = resample_points(
        np.asarray(merged.positions), target=target, max_variation=None, up=False, scale=1.5
    )
    cli_input = tmp_path / "cloud.ply"
    write_snapshot_ply(cli_input, merged)
    cloud = read_cloud_ply(cli_input)
    cli_points, cli_fits = resample_points(cloud.points, target=target, max_variation=None, up=False, scale=1.5)
    assert summary["points"] == len(job_points)
    cli = tmp_path / "cli.ply"
    write_resampled_cloud(
        cli, source_points=cloud.points, covariances=cloud.covariances, fidelity=cloud.fidelity,
        count=cloud.count, points=cli_points, fits=cli_fits, comment="interop",
    )  # fmt: skip
    source = snapshot_columns(merged)
    where = {tuple(row): i for i, row in enumerate(np.stack([source[a] for a in "xyz"], axis=1).tolist())}
    for path, (points, fits_) in ((job, (job_points, job_fits)), (cli, (cli_points, cli_fits))):
        by_plyfile = plyfile_columns(path)
        rows = [where[tuple(row)] for row in np.stack([by_plyfile[a] for a in "xyz"], axis=1).tolist()]
        assert len(rows) == len(points) == len(set(rows))
        kept = {name: values[rows] for name, values in source.items()}
        fits = {name: fits_.normals[:, axis].astype(np.float32) for axis, name in enumerate(("nx", "ny", "nz"))}
        fits["confidence"] = np.asarray(fits_.confidence).astype(np.float32)
        assert_cloud_file(path, kept | fits, capfd)


def test_reconstructed_mesh(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    """`scanfuse reconstruct` and the reconstruct job (reconstruct_points) on the shipped bunny scan."""
    import fusion
    from ingest.ply import read_ply_points
    from ingest.sample_data import sample_path
    from service.applications import reconstruct_points

    points = read_ply_points(sample_path("bunny/bun000-every20th.ply"))
    summary = reconstruct_points(points, tmp_path / "mesh.ply", resolution=16, scale=1.5, iterations=20)
    vertices, faces = fusion.reconstruct_mesh(points, resolution=16, scale=1.5, iterations=20)
    assert summary["vertices"] == len(vertices) > 100 and summary["triangles"] == len(faces)
    assert_mesh_file(tmp_path / "mesh.ply", vertices, faces, capfd)


def test_mesh_and_points_writers(tmp_path: Path, rng: np.random.Generator, capfd: pytest.CaptureFixture[str]) -> None:
    vertices = rng.normal(size=(50, 3))
    faces = rng.integers(0, 50, (80, 3))
    write_ply_mesh(tmp_path / "m.ply", vertices, faces, comment="interop")
    stream = io.BytesIO()
    write_ply_mesh(stream, vertices, faces, comment="interop")
    assert stream.getvalue() == (tmp_path / "m.ply").read_bytes()
    assert_mesh_file(tmp_path / "m.ply", vertices, faces, capfd)
    write_ply_points(tmp_path / "p.ply", vertices)
    by_plyfile = plyfile_columns(tmp_path / "p.ply")
    by_open3d = open3d_columns(tmp_path / "p.ply", capfd)
    assert list(by_plyfile) == ["x", "y", "z"] and sorted(by_open3d) == ["x", "y", "z"]
    for axis, name in enumerate("xyz"):
        assert np.array_equal(by_plyfile[name], vertices[:, axis].astype(np.float32))
        assert np.array_equal(by_open3d[name], vertices[:, axis].astype(np.float32))


def assert_mesh_file(path: Path, vertices: Any, faces: Any, capfd: pytest.CaptureFixture[str]) -> None:
    """Open3D's read_triangle_mesh and plyfile read exactly the float32 vertices and the triangles."""
    data = plyfile.PlyData.read(path)
    assert [element.name for element in data.elements] == ["vertex", "face"]
    assert data["vertex"].data.dtype.names == ("x", "y", "z")
    by_plyfile = np.stack([data["vertex"].data[a] for a in "xyz"], axis=1)
    assert np.array_equal(by_plyfile, np.asarray(vertices).astype(np.float32))
    assert np.array_equal(np.stack(data["face"].data["vertex_indices"]), faces)
    mesh = o3d.io.read_triangle_mesh(str(path))
    log = capfd.readouterr()
    assert "warning" not in (log.out + log.err).lower(), log.out + log.err
    assert np.array_equal(np.asarray(mesh.vertices), np.asarray(vertices).astype(np.float32).astype(np.float64))
    assert np.array_equal(np.asarray(mesh.triangles), faces)
