"""Issue 7 benchmark: re-sampling, L(S) and reconstruction on the real Stanford bunny at two resolutions.

    .venv/bin/python benchmarks/bench_applications.py [--shared ../shared/data] [--repeats 3] [--resolution 64 128]

The input is the merged bunny cloud of ``reconstruct_bunny.py`` (all ten scans of bun.conf in the common frame,
the plain union: 362k points, stray points included). A "resolution" R is the grid of ``fusion.reconstruct_mesh``
at R cells along the longest side of the bounding box plus 5% (R = 64: ~3.0 mm cells, R = 128: ~1.5 mm). The
re-sampling and L(S) runs use the cloud reconstruct_mesh itself fits at R: the merged points thinned to one
point (the mean) per cell of that grid (``fusion.active_contours.thin_to_grid``), N points.

- Re-sampling (Sec. 6.1): ``fusion.downsample(target=N // 2)`` and ``fusion.upsample(target=1.5 N)`` with their
  defaults (scale 1, k 8; batches of 1% / 5% of N). Wall time, points per second, and the samples refitted over
  all batches against N and against a refit from scratch after every batch (the sum of the batch counts);
  ``fusion.analyze(N)`` is timed too, for what one refit from scratch costs.
- L(S) (Sec. 6): ``fusion.surface_likelihood`` of bun_zipper.ply (the mesh, default quadrature step = median
  sigma / 4) against ``fusion.analyze`` of the thinned cloud, and of a copy of the mesh offset by 1 mm outwards
  along its vertex normals (sanity: it must score lower). Only the true mesh is timed.
- Reconstruction (Sec. 6.3): ``fusion.reconstruct_mesh`` of the full merged cloud at each R, and Open3D's Poisson
  (depth 8 and 9, normals from 30 nearest neighbours oriented to the scanners) of the same cloud, each run in a
  fresh spawned process with the functions of reconstruct_bunny.py (time, peak RSS above the process's size
  before the run, tracemalloc peak for scanfuse; Chamfer, Hausdorff and 95th percentiles in mm to bun_zipper.ply
  from 200k area-uniform samples per mesh, measured on the first repeat's mesh: the runs are deterministic).
  reconstruct_mesh's phases are timed from its progress callback.

Times are medians of ``--repeats`` runs (default 3 for everything; keep it there for a run of ~7 minutes on two
cores). Prints a Markdown report for docs/BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import importlib.metadata
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from _machine import machine  # run as a script: benchmarks/ is on sys.path
from numpy.typing import NDArray
from reconstruct_bunny import _run_poisson, _run_scanfuse, compare, load_merged, run_isolated, watertight

import fusion
from fusion.active_contours import thin_to_grid
from fusion.comparison import surface_quadrature
from ingest.ply import read_ply_mesh

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
T = TypeVar("T")
ROOT = Path(__file__).resolve().parents[1]
MARGIN = 0.05  # reconstruct_mesh's grid: the bounding box plus 5% of its longest side on every side
OFFSET = 0.001  # m, the offset copy of bun_zipper for the L(S) sanity check
POISSON_SCALE = 1.1  # Open3D's default: the Poisson octree's cube is the bounding box's longest side times this
# reconstruct_mesh's progress marks at the end of each phase (see fusion.active_contours.reconstruct_mesh).
PHASES = (
    ("thin", 0.02),
    ("fits", 0.1),
    ("F_P on grid + g", 0.3),
    ("initial contour + flow", 0.9),
    ("marching cubes", 0.95),
    ("vertex projection", 1.0),
)


def timed(fn: Callable[[], T], repeats: int) -> tuple[float, T]:
    """(median wall time of ``repeats`` calls, the first call's result)."""
    times, first = [], None
    for i in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
        if i == 0:
            first = out
    return statistics.median(times), first  # type: ignore[return-value]


def grid_cell(points: FloatArray, resolution: int) -> tuple[FloatArray, float]:
    """(lower corner, cell size) of reconstruct_mesh's grid at ``resolution``."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    span = float((hi - lo).max())
    return lo - MARGIN * span, (1 + 2 * MARGIN) * span / resolution


def vertex_normals(vertices: FloatArray, faces: IntArray) -> FloatArray:
    """Area-weighted vertex normals, turned outwards (positive signed volume) for a mostly closed mesh."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    face_normals = np.cross(b - a, c - a)
    out = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(out, faces[:, corner], face_normals)
    signed_volume = float(np.einsum("ij,ij->", a, np.cross(b, c))) / 6.0
    out /= np.maximum(np.linalg.norm(out, axis=1), 1e-300)[:, None]
    result: FloatArray = out if signed_volume >= 0 else -out
    return result


def bench_resampling(cloud: FloatArray, repeats: int) -> dict[str, Any]:
    n = len(cloud)
    analyze_s, _ = timed(lambda: fusion.analyze(cloud), repeats)
    rows = []
    for name, call, target in (
        ("downsample", fusion.downsample, n // 2),
        ("upsample", fusion.upsample, round(1.5 * n)),
    ):
        seconds, result = timed(functools.partial(call, cloud, target=target), repeats)
        scratch = sum(step.count for step in result.steps)
        rows.append(
            {
                "operation": f"{name} to {target:,}",
                "count": len(result.points),
                "seconds": seconds,
                "batches": len(result.steps),
                "refitted": result.refitted,
                "scratch": scratch,
                "changed": abs(len(result.points) - n),
            }
        )
    return {"analyze": analyze_s, "rows": rows}


def bench_likelihood(cloud: FloatArray, mesh: tuple[FloatArray, IntArray], repeats: int) -> dict[str, float]:
    vertices, faces = mesh
    fits = fusion.analyze(cloud)
    step = 0.25 * float(np.median(fits.sigma[fits.sigma > 0]))  # surface_likelihood's default step
    quadrature = len(surface_quadrature(vertices, faces=faces, step=step)[1])
    seconds, true_value = timed(lambda: fusion.surface_likelihood(fits, vertices, faces=faces), repeats)
    moved = vertices + OFFSET * vertex_normals(vertices, faces)
    offset_value = fusion.surface_likelihood(fits, moved, faces=faces)
    return {
        "seconds": seconds,
        "quadrature": quadrature,
        "step": step,
        "true": true_value,
        "offset": offset_value,
    }


def phase_times(marks: list[tuple[float, float]]) -> dict[str, float]:
    """Seconds per phase of reconstruct_mesh from its progress marks (fraction, elapsed)."""
    out, previous = {}, 0.0
    for name, fraction in PHASES:
        # The last mark at or below the phase's end fraction closes it (the flow reports as it goes).
        at = max((t for f, t in marks if f <= fraction + 1e-9), default=previous)
        out[name] = at - previous
        previous = at
    return out


def bench_reconstruction(
    points: FloatArray,
    rays: FloatArray,
    mesh: tuple[FloatArray, IntArray],
    resolutions: list[int],
    depths: list[int],
    repeats: int,
) -> list[dict[str, Any]]:
    span = float((points.max(axis=0) - points.min(axis=0)).max())
    runs: list[tuple[str, str, Callable[[str, str, int, Any], None], int, float]] = [
        ("scanfuse reconstruct_mesh", f"{r} cells", _run_scanfuse, r, grid_cell(points, r)[1]) for r in resolutions
    ]
    runs += [("Open3D Poisson", f"depth {d}", _run_poisson, d, POISSON_SCALE * span / 2**d) for d in depths]
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        cloud = os.path.join(folder, "merged.npz")
        np.savez(cloud, points=points, rays=rays)
        for label, setting, target, parameter, cell in runs:
            stats, first = [], None
            for i in range(repeats):
                s, vertices, faces = run_isolated(target, cloud, parameter)
                stats.append(s)
                if i == 0:
                    first = (vertices, faces)
            assert first is not None
            vertices, faces = first
            phases = None
            if "progress" in stats[0]:
                per_run = [phase_times(s["progress"]) for s in stats]
                phases = {name: statistics.median(p[name] for p in per_run) for name, _ in PHASES}
            rows.append(
                {
                    "label": label,
                    "setting": setting,
                    "cell": cell,
                    "seconds": statistics.median(s["seconds"] for s in stats),
                    "spread": (min(s["seconds"] for s in stats), max(s["seconds"] for s in stats)),
                    "rss_mb": statistics.median(s["rss_mb"] for s in stats),
                    "traced_mb": statistics.median(s["traced_mb"] for s in stats),
                    "vertices": len(vertices),
                    "faces": len(faces),
                    "watertight": watertight(faces),
                    "phases": phases,
                    **compare(vertices, faces, mesh),
                }
            )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--resolution", type=int, nargs="+", default=[64, 128])
    parser.add_argument("--depth", type=int, nargs="+", default=[8, 9])
    args = parser.parse_args()
    folder = args.shared / "stanford-bunny-scans"
    if not folder.is_dir():
        raise SystemExit(f"bench_applications: needs the real bunny scans at {folder} (../shared/data)")
    began = time.perf_counter()
    points, rays = load_merged(args.shared)
    mesh = read_ply_mesh(folder / "reconstruction" / "bun_zipper.ply")

    per_resolution = []
    for r in args.resolution:
        origin, cell = grid_cell(points, r)
        cloud = thin_to_grid(points, origin=origin, voxel=cell)
        per_resolution.append(
            (r, cell, len(cloud), bench_resampling(cloud, args.repeats), bench_likelihood(cloud, mesh, args.repeats))
        )
    reconstruction = bench_reconstruction(points, rays, mesh, args.resolution, args.depth, args.repeats)
    total = time.perf_counter() - began

    import open3d
    import scipy

    print(f"## Applications (issue 7): re-sampling, L(S), reconstruction — {datetime.date.today().isoformat()}\n")
    print(
        f"Machine: {machine()}, scipy {scipy.__version__}, scikit-image {importlib.metadata.version('scikit-image')}, "
        f"Open3D {open3d.__version__}. Data: the real Stanford bunny, {len(points):,} points (10 scans of bun.conf, "
        f"merged); reference bun_zipper.ply ({len(mesh[0]):,} vertices, {len(mesh[1]):,} triangles). "
        f"Medians of {args.repeats} runs; whole benchmark {total / 60:.1f} min.\n"
    )
    print("### Re-sampling (fusion.downsample / fusion.upsample on the cloud thinned to the R-grid)\n")
    print(
        "| R | cell (mm) | N | operation | result | time (s) | N/s | points removed or inserted /s | batches | "
        "refitted | refitted / N | refits from scratch | refitted / from scratch | analyze(N) (s) |"
    )
    print("| ---: | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r, cell, n, res, _ in per_resolution:
        for row in res["rows"]:
            print(
                f"| {r} | {cell * 1e3:.2f} | {n:,} | {row['operation']} | {row['count']:,} | {row['seconds']:.2f} | "
                f"{n / row['seconds']:,.0f} | {row['changed'] / row['seconds']:,.0f} | {row['batches']} | "
                f"{row['refitted']:,} | {row['refitted'] / n:.1f} | {row['scratch']:,} | "
                f"{row['refitted'] / row['scratch']:.0%} | {res['analyze']:.3f} |"
            )
    print("\n### L(S) of bun_zipper.ply against fusion.analyze of the thinned cloud\n")
    print(
        "| R | N fits | quadrature step (mm) | quadrature points | time (s) | L(bun_zipper) | "
        "L(offset 1 mm out) | offset / true |"
    )
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r, _, n, _, lik in per_resolution:
        print(
            f"| {r} | {n:,} | {lik['step'] * 1e3:.3f} | {lik['quadrature']:,} | {lik['seconds']:.2f} | "
            f"{lik['true']:.4f} | {lik['offset']:.4f} | {lik['offset'] / lik['true']:.2f} |"
        )
    print("\n### Reconstruction of the full merged cloud (fresh process per run; distances in mm to bun_zipper)\n")
    base = {row["setting"]: row for row in reconstruction if row["label"].startswith("Open3D")}
    reference = base.get("depth 8")
    print(
        "| method | setting | finest cell (mm) | time (s) | min-max (s) | time / Poisson d8 | peak RSS (MB) | "
        "traced peak (MB) | vertices | triangles | watertight | Chamfer | p95 rec->ref | p95 ref->rec | Hausdorff |"
    )
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- | ---: | ---: | ---: | ---: |")
    for row in reconstruction:
        ratio = f"{row['seconds'] / reference['seconds']:.2f}" if reference else "-"
        traced = "-" if np.isnan(row["traced_mb"]) else f"{row['traced_mb']:.0f}"
        lo, hi = row["spread"]
        print(
            f"| {row['label']} | {row['setting']} | {row['cell'] * 1e3:.2f} | {row['seconds']:.1f} | "
            f"{lo:.1f}-{hi:.1f} | {ratio} | {row['rss_mb']:.0f} | {traced} | {row['vertices']:,} | "
            f"{row['faces']:,} | {'yes' if row['watertight'] else 'no'} | {row['chamfer'] * 1e3:.3f} | "
            f"{row['p95_rec_ref'] * 1e3:.3f} | {row['p95_ref_rec'] * 1e3:.3f} | {row['hausdorff'] * 1e3:.2f} |"
        )
    print("\n### reconstruct_mesh time by phase (s, medians)\n")
    print("| R | " + " | ".join(name for name, _ in PHASES) + " | total |")
    print("| ---: |" + " ---: |" * (len(PHASES) + 1))
    for row in reconstruction:
        if row["phases"] is not None:
            cells = " | ".join(f"{row['phases'][name]:.2f}" for name, _ in PHASES)
            print(f"| {row['setting'].split()[0]} | {cells} | {row['seconds']:.1f} |")


if __name__ == "__main__":
    main()
