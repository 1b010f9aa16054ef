"""Fuzz the PLY readers: ``ingest.ply.read_cloud_ply`` (clouds with uncertainty, any vertex PLY) and
``read_ply_mesh`` (vertex + face elements) on the input written to a file."""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fuzz._harness import main

_PATH: list[Path] = []


def _path() -> Path:
    if not _PATH:
        folder = Path("/dev/shm") if Path("/dev/shm").is_dir() else Path(tempfile.gettempdir())
        _PATH.append(Path(tempfile.mkdtemp(prefix="scanfuse-fuzz-ply-", dir=folder)) / "input.ply")
    return _PATH[0]


def one_input(data: bytes) -> None:
    from ingest import IngestError
    from ingest.ply import read_cloud_ply, read_ply_mesh

    path = _path()
    path.write_bytes(data)
    for reader in (read_cloud_ply, read_ply_mesh):
        try:
            reader(path)
        except (IngestError, ValueError):
            pass


def seeds() -> list[bytes]:
    """The shipped bunny scan (ASCII), a binary cloud with uncertainty and a binary mesh."""
    import numpy as np

    from ingest.ply import write_cloud_ply, write_ply_mesh
    from ingest.sample_data import sample_path

    bunny = sample_path("bunny/bun000-every20th.ply").read_bytes()
    lines = bunny.split(b"\n")
    out = [b"\n".join(lines[: lines.index(b"end_header") + 1 + 40]) + b"\n"]  # the header and 40 points
    header = bunny[: bunny.index(b"end_header")].decode()
    count = int(next(line.split()[2] for line in header.splitlines() if line.startswith("element vertex")))
    out[0] = out[0].replace(f"element vertex {count}".encode(), b"element vertex 40")
    points = np.loadtxt(lines[lines.index(b"end_header") + 1 :][:12], usecols=(0, 1, 2))
    with tempfile.TemporaryDirectory() as folder:
        cloud, mesh = Path(folder) / "cloud.ply", Path(folder) / "mesh.ply"
        n = len(points)
        normals = np.tile([0.0, 0.0, 1.0], (n, 1))
        covariances = np.tile(np.eye(3) * 1e-6, (n, 1, 1))
        write_cloud_ply(
            cloud, points, normals=normals, confidence=np.full(n, 0.5), fidelity=np.ones(n),
            count=np.ones(n, np.int64), covariances=covariances,
        )  # fmt: skip
        write_ply_mesh(mesh, points[:4], np.array([[0, 1, 2], [0, 2, 3]]))
        out += [cloud.read_bytes(), mesh.read_bytes()]
    return out


if __name__ == "__main__":
    main("ply", one_input, seeds, instrument=["ingest.ply"])
