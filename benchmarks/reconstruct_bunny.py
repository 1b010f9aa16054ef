"""Sec. 6.3 on real data: reconstruct the Stanford bunny from its merged range scans, against Open3D's Poisson.

    .venv/bin/python benchmarks/reconstruct_bunny.py [--shared ../shared/data] [--resolution 128 ...] [--depth 8 ...]

All ten scans of bun.conf (laser triangulation, ~0.2 mm noise) are brought into the common frame with their
poses and merged as the plain union (362k points; stray points of the scanner's surroundings included, as
given). The same merged cloud goes to

- ``fusion.reconstruct_mesh``: geodesic active contours on the likelihood map (Sec. 6.3), at ``--resolution``
  cells along the longest side, automatic initial contour, pure geodesic flow (balloon 0);
- Open3D's screened Poisson reconstruction (``create_from_point_cloud_poisson``) at octree ``--depth``, with
  normals from ``estimate_normals`` (30 nearest neighbours) oriented towards each scan's scanner (against the
  viewing ray). Untrimmed, so that both meshes are closed surfaces.

Each run is a fresh process (spawn), so that its peak resident memory (ru_maxrss) is its own; the table gives the
peak less the process's resident size just before the run (after imports and loading the cloud), and for
scanfuse also the tracemalloc peak of the run (Python and numpy allocations; Open3D's C++ heap is not traced).
Wall time covers normals + Poisson for Open3D and the whole of ``reconstruct_mesh`` for scanfuse.

Accuracy against bun_zipper.ply: 200k points spread uniformly by area on each mesh; d(A -> B) the point-to-
triangle distance of A's points to mesh B (``fusion.reconstruction.distance_to_mesh``). Chamfer = mean d(rec ->
ref) + mean d(ref -> rec); Hausdorff = max of the two maxima. bun_zipper is open at the bottom (the scans did not
see it), where both closed reconstructions add surface; that, and the stray points, dominate the Hausdorff
distance, so the 95th percentiles are given too. Prints a Markdown report.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.metadata
import multiprocessing as mp
import os
import resource
import tempfile
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
ROOT = Path(__file__).resolve().parents[1]
SAMPLES = 200_000
SEED = 2004


def load_merged(shared: Path) -> tuple[FloatArray, FloatArray]:
    """(points (N, 3), viewing rays (N, 3)) of all bunny scans in the common frame."""
    from ingest import PointSetFrame, frame_to_points, open_source

    points, rays = [], []
    for frame in open_source("dataset", path=shared / "stanford-bunny-scans" / "data"):
        if not isinstance(frame, PointSetFrame):
            raise SystemExit("reconstruct_bunny: the bunny dataset's frames are range scans (point sets)")
        cloud = frame_to_points(frame)
        direction = frame.view_directions
        if frame.pose is not None:
            direction = direction @ frame.pose[:3, :3].T
        points.append(cloud.points)
        rays.append(direction)
    return np.concatenate(points), np.concatenate(rays)


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _run_scanfuse(cloud: str, out: str, resolution: int, queue: Any) -> None:
    import fusion

    data = np.load(cloud)
    points = data["points"]
    before = _peak_rss_mb()
    marks: list[tuple[float, float]] = []  # (fraction reported, seconds since start): the phases of the run
    tracemalloc.start()
    start = time.perf_counter()
    vertices, faces = fusion.reconstruct_mesh(
        points, resolution=resolution, progress=lambda f: marks.append((f, time.perf_counter() - start))
    )
    seconds = time.perf_counter() - start
    _, traced = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    np.savez(out, vertices=vertices, faces=faces)
    stats = {"seconds": seconds, "rss_mb": _peak_rss_mb() - before, "traced_mb": traced / 2**20}
    queue.put(stats | {"progress": marks})


def _run_poisson(cloud: str, out: str, depth: int, queue: Any) -> None:
    import open3d as o3d

    data = np.load(cloud)
    points, rays = data["points"], data["rays"]
    before = _peak_rss_mb()
    start = time.perf_counter()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
    normals = np.asarray(pcd.normals)
    flip = np.einsum("ij,ij->i", normals, rays) > 0  # normals face the scanner, against the viewing ray
    normals[flip] *= -1
    pcd.normals = o3d.utility.Vector3dVector(normals)
    mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=depth)
    seconds = time.perf_counter() - start
    np.savez(out, vertices=np.asarray(mesh.vertices), faces=np.asarray(mesh.triangles).astype(np.int64))
    queue.put({"seconds": seconds, "rss_mb": _peak_rss_mb() - before, "traced_mb": float("nan")})


def run_isolated(target: Any, cloud: str, parameter: int) -> tuple[dict[str, Any], FloatArray, NDArray[np.int64]]:
    """Run ``target`` in a fresh spawned process; return its measurements and the mesh it wrote."""
    context = mp.get_context("spawn")
    queue = context.Queue()
    with tempfile.TemporaryDirectory() as folder:
        out = os.path.join(folder, "mesh.npz")
        process = context.Process(target=target, args=(cloud, out, parameter, queue))
        process.start()
        stats = queue.get()
        process.join()
        if process.exitcode != 0:
            raise SystemExit(f"reconstruct_bunny: {target.__name__} failed with exit code {process.exitcode}")
        mesh = np.load(out)
        return stats, mesh["vertices"], mesh["faces"]


def sample_surface(vertices: FloatArray, faces: NDArray[np.int64], count: int, rng: np.random.Generator) -> FloatArray:
    """``count`` points uniformly distributed by area over the triangles."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    chosen = rng.choice(len(faces), size=count, p=area / area.sum())
    u, v = rng.random(count), rng.random(count)
    outside = u + v > 1
    u[outside], v[outside] = 1 - u[outside], 1 - v[outside]
    out: FloatArray = a[chosen] + u[:, None] * (b - a)[chosen] + v[:, None] * (c - a)[chosen]
    return out


def compare(
    vertices: FloatArray, faces: NDArray[np.int64], reference: tuple[FloatArray, NDArray[np.int64]]
) -> dict[str, float]:
    from fusion.reconstruction import distance_to_mesh

    rng = np.random.default_rng(SEED)
    ref_vertices, ref_faces = reference
    there = distance_to_mesh(sample_surface(vertices, faces, SAMPLES, rng), ref_vertices, ref_faces)
    back = distance_to_mesh(sample_surface(ref_vertices, ref_faces, SAMPLES, rng), vertices, faces)
    return {
        "chamfer": float(there.mean() + back.mean()),
        "rec_ref": float(there.mean()),
        "ref_rec": float(back.mean()),
        "hausdorff": float(max(there.max(), back.max())),
        "p95_rec_ref": float(np.percentile(there, 95)),
        "p95_ref_rec": float(np.percentile(back, 95)),
    }


def watertight(faces: NDArray[np.int64]) -> bool:
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool(np.all(counts == 2))


def main() -> None:
    from _machine import machine  # run as a script: benchmarks/ is on sys.path

    from ingest.ply import read_ply_mesh

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--resolution", type=int, nargs="+", default=[128])
    parser.add_argument("--depth", type=int, nargs="+", default=[8, 9])
    args = parser.parse_args()
    points, rays = load_merged(args.shared)
    reference = read_ply_mesh(args.shared / "stanford-bunny-scans" / "reconstruction" / "bun_zipper.ply")
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        cloud = os.path.join(folder, "merged.npz")
        np.savez(cloud, points=points, rays=rays)
        runs: list[tuple[str, str, Callable[[str, str, int, Any], None], int]] = [
            ("scanfuse geodesic active contours", f"{r} cells", _run_scanfuse, r) for r in args.resolution
        ]
        runs += [("Open3D Poisson", f"depth {d}", _run_poisson, d) for d in args.depth]
        for label, setting, target, parameter in runs:
            stats, vertices, faces = run_isolated(target, cloud, parameter)
            rows.append(
                (
                    label,
                    setting,
                    stats,
                    len(vertices),
                    len(faces),
                    watertight(faces),
                    compare(vertices, faces, reference),
                )
            )
    import open3d
    import scipy

    print(f"## Bunny reconstruction from the merged scans — {datetime.date.today().isoformat()}\n")
    print(
        f"Machine: {machine()}, scipy {scipy.__version__}, scikit-image {importlib.metadata.version('scikit-image')}, "
        f"Open3D {open3d.__version__}. "
        f"Input: {len(points)} points (10 scans of bun.conf, merged). Distances in mm to bun_zipper.ply.\n"
    )
    print(
        "| method | setting | time (s) | peak RSS (MB) | traced peak (MB) | vertices | triangles | watertight | "
        "Chamfer | mean rec->ref | mean ref->rec | p95 rec->ref | p95 ref->rec | Hausdorff |"
    )
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for label, setting, stats, nv, nf, closed, m in rows:
        traced = "-" if np.isnan(stats["traced_mb"]) else f"{stats['traced_mb']:.0f}"
        print(
            f"| {label} | {setting} | {stats['seconds']:.1f} | {stats['rss_mb']:.0f} | {traced} | {nv} | {nf} | "
            f"{'yes' if closed else 'no'} | {m['chamfer'] * 1e3:.3f} | {m['rec_ref'] * 1e3:.3f} | "
            f"{m['ref_rec'] * 1e3:.3f} | {m['p95_rec_ref'] * 1e3:.3f} | {m['p95_ref_rec'] * 1e3:.3f} | "
            f"{m['hausdorff'] * 1e3:.2f} |"
        )


if __name__ == "__main__":
    main()
