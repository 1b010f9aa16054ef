"""Fig. 9 of Pauly, Mitra & Guibas 2004 (Sec. 6.2, "Combining Surface Scans") measured on real scans.

    .venv/bin/python benchmarks/fig9_bunny.py [--shared ../shared/data] [--images docs/images] [--sweep]

Two overlapping Stanford bunny scans (bun000, bun045; laser triangulation, ~0.2 mm noise) are brought into
the common frame with their bun.conf poses and corrupted with strong Gaussian noise, each in a different
half of their overlap (scan A where x > the overlap's median x, scan B where x < it). They are merged as
in Sec. 6.2 (the union, each sample carrying a fidelity weight) with and without the weights, every merged
point is projected onto the [AA03] weighted least-squares surface (``fusion.reconstruction.wls_project``),
and the result is compared with the zipper reconstruction ``bun_zipper.ply`` by point-to-triangle distance.
Prints a Markdown report (for docs/FIG9.md) and writes docs/images/fig9-*.png.

The corruption is *not* written into the covariances in the main rows: the scans keep the scanner's noise
model, and the fidelity weight is the per-scan confidence alone, which drops where a scan is noisy because
the local fits get worse (Sec. 3.2), not because anything told it. One extra row gives the case where the
noise is known (Omega_i += sigma^2 I on the corrupted points) and weights are confidence x inverse variance.
"""

from __future__ import annotations

import argparse
import datetime
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from fusion.reconstruction import MergedScans, distance_to_mesh, merge_scans, wls_project
from ingest import frame_to_points, open_source
from ingest.ply import read_ply_mesh

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
ROOT = Path(__file__).resolve().parents[1]
SCANS = ("bun000.ply", "bun045.ply")  # the first two bmesh lines of bun.conf
KEEP = 1.0 / 3.0  # random share of each scan's points kept, for speed
SIGMA = 0.002  # m, per axis: 10x the scanner's ~0.2 mm
SMALL_H = 0.002  # m, the reconstruction kernel h of exp(-d^2 / h^2)
LARGE_H = 0.005  # m, the "larger kernel" of Fig. 9's bottom middle
SCALE, K = 1.0, 8  # per-scan local fits: sigma_i = SCALE * eta_i from K neighbours (Eq. 11)
OVERLAP_RADIUS = 0.002  # m: a point is in the overlap when the other scan has a point this close
SEED = 2004
ERROR_SCALE_MM = 0.6  # colour scale of the error images


@dataclass(frozen=True, eq=False)
class Setup:
    """The two corrupted scans, their clean originals and the reference mesh (all in metres)."""

    clean: list[FloatArray]
    noisy: list[FloatArray]
    covariances: list[FloatArray]  # the scanner's noise model (the corruption is not in it)
    known_covariances: list[FloatArray]  # covariances + SIGMA^2 I on the corrupted points
    corrupted: list[BoolArray]
    split_x: float
    vertices: FloatArray
    faces: NDArray[np.int64]

    @property
    def corrupted_all(self) -> BoolArray:
        return np.concatenate(self.corrupted)


@dataclass(frozen=True, eq=False)
class Result:
    """One reconstruction: the projected merged points and their distances to the reference (m)."""

    label: str
    kernel_width: float
    merged: MergedScans
    projected: FloatArray
    distance: FloatArray
    surface_distance: FloatArray  # reference vertices near the data, projected, then measured (NaN: not done)
    seconds: float


def prepare(shared: Path, *, keep: float = KEEP, sigma: float = SIGMA, seed: int = SEED) -> Setup:
    """Load bun000 + bun045 in the common frame, keep a random ``keep`` share, corrupt the overlap halves."""
    folder = shared / "stanford-bunny-scans"
    source = open_source("dataset", path=folder / "data", limit=len(SCANS))
    if list(getattr(source, "names", [])) != list(SCANS):
        raise SystemExit(f"fig9_bunny: expected the first scans of bun.conf to be {SCANS}")
    rng = np.random.default_rng(seed)
    clean, covariances = [], []
    for frame in source:
        points, cov = frame_to_points(frame)
        rows = np.sort(rng.choice(len(points), size=round(keep * len(points)), replace=False))
        clean.append(points[rows])
        covariances.append(cov[rows])
    a, b = clean
    in_overlap = [cKDTree(b).query(a)[0] < OVERLAP_RADIUS, cKDTree(a).query(b)[0] < OVERLAP_RADIUS]
    split_x = float(np.median(np.concatenate([a[in_overlap[0], 0], b[in_overlap[1], 0]])))
    corrupted = [in_overlap[0] & (a[:, 0] > split_x), in_overlap[1] & (b[:, 0] < split_x)]
    noisy, known = [], []
    for points, cov, mask in zip(clean, covariances, corrupted, strict=True):
        out = points.copy()
        out[mask] += rng.normal(scale=sigma, size=(int(mask.sum()), 3))
        noisy.append(out)
        with_noise = cov.copy()
        with_noise[mask] += sigma**2 * np.eye(3)
        known.append(with_noise)
    vertices, faces = read_ply_mesh(folder / "reconstruction" / "bun_zipper.ply")
    return Setup(clean, noisy, covariances, known, corrupted, split_x, vertices, faces)


def merge(setup: Setup, weighting: str) -> MergedScans:
    """weighting: 'none' (plain union), 'confidence' (w = c), 'known' (w = c (1 mm)^2 / (tr Omega / 3))."""
    if weighting == "known":
        scans = list(zip(setup.noisy, setup.known_covariances, strict=True))
        return merge_scans(scans, fidelity=True, inverse_variance=True, scale=SCALE, k=K)
    scans = list(zip(setup.noisy, setup.covariances, strict=True))
    return merge_scans(scans, fidelity=weighting == "confidence", scale=SCALE, k=K)


def reference_queries(setup: Setup) -> FloatArray:
    """Reference vertices within 1 mm of a clean scan point: where the scans saw the surface."""
    near = cKDTree(np.concatenate(setup.clean)).query(setup.vertices)[0] < 0.001
    queries: FloatArray = setup.vertices[near]
    return queries


def reconstruct(
    setup: Setup,
    merged: MergedScans,
    *,
    label: str,
    kernel_width: float,
    weights: FloatArray | None,
    surface: bool = True,
) -> Result:
    """Project the merged points (and, with ``surface``, the reference vertices near the data) onto the WLS
    surface of the merged points with the given fidelity weights, and measure both against bun_zipper."""
    start = time.perf_counter()
    projected = wls_project(merged.points, merged.points, weights=weights, kernel_width=kernel_width)
    seconds = time.perf_counter() - start
    distance = distance_to_mesh(projected, setup.vertices, setup.faces)
    surface_distance = np.full(1, np.nan)
    if surface:
        queries = wls_project(reference_queries(setup), merged.points, weights=weights, kernel_width=kernel_width)
        surface_distance = distance_to_mesh(queries, setup.vertices, setup.faces)
    return Result(label, kernel_width, merged, projected, distance, surface_distance, seconds)


def rms(values: FloatArray) -> float:
    return float(np.sqrt(np.mean(values**2)))


def table(setup: Setup, results: list[Result], merged_input: MergedScans) -> str:
    bad = setup.corrupted_all
    head = "| reconstruction | h (mm) | median all | RMS all | median corrupted | RMS corrupted | median clean |"
    head += " RMS surface | time (s) |\n| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n"
    raw = distance_to_mesh(merged_input.points, setup.vertices, setup.faces)
    floor = distance_to_mesh(np.concatenate(setup.clean), setup.vertices, setup.faces)
    lines = [
        f"| merged input, not projected | - | {_mm(np.median(raw))} | {_mm(rms(raw))} | {_mm(np.median(raw[bad]))} "
        f"| {_mm(rms(raw[bad]))} | {_mm(np.median(raw[~bad]))} | - | - |",
        f"| clean scans before corruption, not projected | - | {_mm(np.median(floor))} | {_mm(rms(floor))} | "
        f"{_mm(np.median(floor[bad]))} | {_mm(rms(floor[bad]))} | {_mm(np.median(floor[~bad]))} | - | - |",
    ]
    for r in results:
        d = r.distance
        lines.append(
            f"| {r.label} | {r.kernel_width * 1e3:g} | {_mm(np.median(d))} | {_mm(rms(d))} | {_mm(np.median(d[bad]))} "
            f"| {_mm(rms(d[bad]))} | {_mm(np.median(d[~bad]))} | {_mm(rms(r.surface_distance))} | {r.seconds:.1f} |"
        )
    return head + "\n".join(lines) + "\n"


def _mm(value: float | np.floating) -> str:
    return f"{float(value) * 1e3:.3f}"


def mesh_section(vertices: FloatArray, faces: NDArray[np.int64], y: float) -> FloatArray:
    """(S, 2, 3) segments where the plane Y = y cuts the mesh's triangles."""
    tri = vertices[faces]  # (F, 3, 3)
    side = tri[:, :, 1] - y
    cut = (side.min(axis=1) < 0) & (side.max(axis=1) > 0)
    tri, side = tri[cut], side[cut]
    # With sides classed as < 0 or >= 0, exactly two of the three edges of a cut triangle change class.
    points, crosses = [], []
    for i, j in ((0, 1), (1, 2), (2, 0)):
        crosses.append((side[:, i] < 0) != (side[:, j] < 0))
        with np.errstate(invalid="ignore", divide="ignore"):
            t = side[:, i] / (side[:, i] - side[:, j])
            points.append(tri[:, i] + t[:, None] * (tri[:, j] - tri[:, i]))
    stacked, mask = np.stack(points, axis=1), np.stack(crosses, axis=1)
    segments: FloatArray = stacked[mask].reshape(-1, 2, 3)
    return segments


def slab_y(setup: Setup) -> float:
    """A Y at which a 1 mm slab crosses many corrupted points of both scans."""
    ys = [points[mask, 1] for points, mask in zip(setup.clean, setup.corrupted, strict=True)]
    bins = np.arange(min(y.min() for y in ys), max(y.max() for y in ys), 0.005)
    both = np.minimum(*(np.histogram(y, bins)[0] for y in ys))
    return float(bins[int(np.argmax(both))] + 0.0025)


def _save_small(fig: object, path: Path) -> None:
    """Save a figure as a 256-colour PNG (a few times smaller than RGBA for point clouds)."""
    import io

    from PIL import Image

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")  # type: ignore[attr-defined]
    buffer.seek(0)
    Image.open(buffer).convert("RGB").quantize(colors=256).save(path, optimize=True)


def images(setup: Setup, merged: MergedScans, results: list[Result], folder: Path) -> list[Path]:
    """fig9-merged.png (inputs, merged cloud by fidelity weight), fig9-reconstructions.png (by error, slices)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    folder.mkdir(parents=True, exist_ok=True)
    order = np.argsort(merged.points[:, 2])  # view along -z of bun000 (its scanner's view), far points first
    xy = merged.points[order, :2] * 1e3
    style = {"s": 0.8, "linewidths": 0}

    def frame(ax: object) -> None:
        ax.set_aspect("equal")  # type: ignore[attr-defined]
        ax.set_xticks([])  # type: ignore[attr-defined]
        ax.set_yticks([])  # type: ignore[attr-defined]

    paths = []
    fig, axes = plt.subplots(1, 4, figsize=(11, 3.0), dpi=72, layout="constrained")
    scan = merged.scan[order]
    bad = setup.corrupted_all[order]
    for index, ax in enumerate(axes[:2]):
        mine = scan == index
        ax.scatter(xy[mine & ~bad, 0], xy[mine & ~bad, 1], c="0.3", **style)
        ax.scatter(xy[mine & bad, 0], xy[mine & bad, 1], c="tab:red", **style)
        ax.set_title(f"scan {'AB'[index]} ({SCANS[index]}), red: +{SIGMA * 1e3:g} mm noise", fontsize=8)
        frame(ax)
    axes[2].scatter(xy[:, 0], xy[:, 1], c="0.3", **style)
    axes[2].set_title("merged, no fidelity weights", fontsize=8)
    frame(axes[2])
    shown = axes[3].scatter(xy[:, 0], xy[:, 1], c=merged.fidelity[order], cmap="gray_r", vmin=0, vmax=1, **style)
    axes[3].set_title("merged, gray: fidelity weight w = c", fontsize=8)
    frame(axes[3])
    fig.colorbar(shown, ax=axes[3], fraction=0.046, pad=0.02)
    paths.append(folder / "fig9-merged.png")
    _save_small(fig, paths[-1])
    plt.close(fig)

    y0 = slab_y(setup)
    section = mesh_section(setup.vertices, setup.faces, y0)[:, :, [0, 2]] * 1e3
    in_slab = np.abs(merged.points[:, 1] - y0) < 0.0005
    window = (setup.split_x * 1e3 - 25.0, setup.split_x * 1e3 + 25.0)
    seen = in_slab & (merged.points[:, 0] * 1e3 > window[0]) & (merged.points[:, 0] * 1e3 < window[1])
    depth = (
        np.percentile(merged.points[seen, 2], 5) * 1e3 - 6.0,
        np.percentile(merged.points[seen, 2], 95) * 1e3 + 6.0,
    )
    errors = {"cmap": "turbo", "vmin": 0.0, "vmax": ERROR_SCALE_MM}
    fig, axes = plt.subplots(
        3, len(results), figsize=(3.6 * len(results), 8.4), dpi=72, layout="constrained", height_ratios=[1.4, 0.8, 0.8]
    )
    for column, r in enumerate(results):
        top, middle, bottom = axes[0, column], axes[1, column], axes[2, column]
        by_z = np.argsort(r.projected[:, 2])
        shown = top.scatter(
            r.projected[by_z, 0] * 1e3, r.projected[by_z, 1] * 1e3, c=r.distance[by_z] * 1e3, **errors, **style
        )
        top.axhline(y0 * 1e3, color="k", lw=0.5, ls=":")
        top.set_title(f"{r.label}, h = {r.kernel_width * 1e3:g} mm\nRMS {rms(r.distance) * 1e3:.3f} mm", fontsize=8)
        frame(top)
        middle.add_collection(LineCollection(list(section), colors="0.55", linewidths=1.0))
        middle.scatter(merged.points[in_slab, 0] * 1e3, merged.points[in_slab, 2] * 1e3, c="0.8", s=3, linewidths=0)
        p, d = r.projected[in_slab], r.distance[in_slab]
        middle.scatter(p[:, 0] * 1e3, p[:, 2] * 1e3, c=d * 1e3, s=4, linewidths=0, **errors)
        middle.axvline(setup.split_x * 1e3, color="k", lw=0.5, ls=":")
        middle.set_xlim(*window)
        middle.set_ylim(*depth)
        middle.set_aspect("equal")
        middle.set_title(f"slice y = {y0 * 1e3:.0f} mm (x, z in mm); grey: input", fontsize=8)
        middle.tick_params(labelsize=7)
        low, high = np.percentile(merged.points[:, 0] * 1e3, [1, 99])
        edges = np.linspace(float(low), float(high), 25)
        centre = 0.5 * (edges[1:] + edges[:-1])
        which = np.digitize(merged.points[:, 0] * 1e3, edges) - 1
        for mask, colour, name in (
            (setup.corrupted_all, "tab:red", "corrupted"),
            (~setup.corrupted_all, "0.2", "clean"),
        ):
            med = [
                np.median(r.distance[mask & (which == b)]) * 1e3 if (mask & (which == b)).sum() > 50 else np.nan
                for b in range(len(centre))
            ]
            p90 = [
                np.percentile(r.distance[mask & (which == b)], 90) * 1e3 if (mask & (which == b)).sum() > 50 else np.nan
                for b in range(len(centre))
            ]
            bottom.plot(centre, med, color=colour, lw=1.2, label=f"median, {name}")
            bottom.plot(centre, p90, color=colour, lw=0.8, ls="--", label=f"90th pct, {name}")
        bottom.axvline(setup.split_x * 1e3, color="k", lw=0.5, ls=":")
        bottom.set_yscale("log")
        bottom.set_ylim(0.03, 6.0)
        bottom.set_xlabel("x (mm)", fontsize=7)
        bottom.set_ylabel("distance (mm), by x bin", fontsize=7)
        bottom.tick_params(labelsize=7)
        if column == 0:
            bottom.legend(fontsize=6, loc="upper left")
    fig.colorbar(shown, ax=axes[:2, -1].tolist(), fraction=0.05, pad=0.02, label="distance to bun_zipper (mm)")
    paths.append(folder / "fig9-reconstructions.png")
    _save_small(fig, paths[-1])
    plt.close(fig)
    return paths


def main() -> None:
    from _machine import machine  # run as a script, benchmarks/ is on sys.path (tests import this file by path)

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--images", type=Path, default=ROOT / "docs" / "images")
    parser.add_argument("--no-images", action="store_true")
    parser.add_argument("--sweep", action="store_true", help="also sweep h with and without fidelity weights")
    args = parser.parse_args()
    started = time.perf_counter()
    setup = prepare(args.shared)
    unweighted = merge(setup, "none")
    weighted = merge(setup, "confidence")
    known = merge(setup, "known")
    results = [
        reconstruct(setup, unweighted, label="no fidelity", kernel_width=SMALL_H, weights=None),
        reconstruct(setup, unweighted, label="no fidelity, larger kernel", kernel_width=LARGE_H, weights=None),
        reconstruct(setup, weighted, label="fidelity w = c", kernel_width=SMALL_H, weights=weighted.fidelity),
        reconstruct(
            setup, known, label="fidelity w = c / var, noise in Omega", kernel_width=SMALL_H, weights=known.fidelity
        ),
    ]
    # The same reconstruction of the scans before corruption: what the kernel alone costs (plane-fit bias).
    pristine = merge_scans(list(zip(setup.clean, setup.covariances, strict=True)), fidelity=False, scale=SCALE, k=K)
    for h in (SMALL_H, LARGE_H):
        results.append(
            reconstruct(setup, pristine, label="uncorrupted scans, no fidelity", kernel_width=h, weights=None)
        )
    bad = setup.corrupted_all
    print(f"## Fig. 9 on the bunny — {datetime.date.today().isoformat()}\n")
    print(
        f"Machine: {machine()}, scipy {scipy.__version__}. Points: {len(setup.noisy[0])} + {len(setup.noisy[1])} "
        f"({KEEP:.2f} of {SCANS[0]} and {SCANS[1]}), corrupted {int(setup.corrupted[0].sum())} + "
        f"{int(setup.corrupted[1].sum())} (split x = {setup.split_x * 1e3:.1f} mm), sigma {SIGMA * 1e3:g} mm per axis; "
        f"reference queries {len(reference_queries(setup))}.\n"
    )
    c = weighted.confidence
    print(
        f"Per-scan confidence c (scale {SCALE:g}, k {K}): median {np.median(c[bad]):.3f} on corrupted points, "
        f"{np.median(c[~bad]):.3f} elsewhere; with the noise in Omega (Eq. 8): {np.median(known.confidence[bad]):.3f} "
        f"and {np.median(known.confidence[~bad]):.3f}.\n"
    )
    print("Distances in mm to bun_zipper.ply (point-to-triangle).\n")
    print(table(setup, results, unweighted))
    print("(Rows 'uncorrupted scans' project the scans before the noise was added; their 'corrupted' columns are")
    print("the same points, clean. 'RMS surface': reference vertices near the data projected, then measured.)\n")
    if args.sweep:
        print("Sweep over h (RMS all / median all / median clean, mm):\n")
        print("| h (mm) | no fidelity | fidelity w = c | fidelity w = c^4 |\n| ---: | --- | --- | --- |")
        for h in (0.0015, 0.002, 0.003, 0.004, 0.005):
            cells = []
            for weights in (None, weighted.fidelity, weighted.fidelity**4):
                r = reconstruct(setup, unweighted, label="", kernel_width=h, weights=weights, surface=False)
                d = r.distance
                cells.append(f"{_mm(rms(d))} / {_mm(np.median(d))} / {_mm(np.median(d[~bad]))}")
            print(f"| {h * 1e3:g} | " + " | ".join(cells) + " |")
        print()
    if not args.no_images:
        for path in images(setup, weighted, [results[0], results[1], results[2]], args.images):
            print(f"wrote {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path} ({path.stat().st_size} B)")
    print(f"\ntotal {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
