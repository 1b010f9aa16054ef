"""The figures of ``scanfuse figures``: PNG reproductions of the paper's Figures 3-8 and 10 from our own maps.

The 2D figures use a seeded synthetic closed curve with a narrow waist (two sheets that come close),
uneven sampling and one noisy section, the situations the paper's figures illustrate. Figure 5 uses a
sparse real scan: every 20th point of the Stanford Bunny scan bun000 (shipped, see ingest/samples).
Figure 8 up-samples the same curve, given exactly, in successive steps (Sec. 6.1); Figure 10 reconstructs it
from noisy samples with a geodesic active contour grown from a circle in the middle (Sec. 6.3).
Colours as in the paper: jet, red = high, blue = low.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

import fusion
from ingest.ply import read_ply_points
from ingest.sample_data import sample_path

FloatArray = NDArray[np.float64]
COLORMAP = "jet"
_GRID = 220


def paper_curve(*, count: int = 160, noise: float = 0.03, seed: int = 7) -> tuple[FloatArray, FloatArray]:
    """A closed 2D curve with a narrow waist, uneven spacing and a noisy section.

    Returns (points (N, 2), noise standard deviation per point (N,)); the noise is already applied.
    """
    rng = np.random.default_rng(seed)
    t = np.sort(rng.random(count) ** 1.15) * 2 * math.pi  # denser near t = 0
    x = 1.6 * np.cos(t)
    y = np.sin(t) * (0.22 + 0.78 * np.cos(t) ** 2)
    sd = np.where((t > 3.3) & (t < 4.2), noise, 0.0)  # one noisy section on the lower-left lobe
    pts = np.stack([x, y], axis=1) + rng.normal(size=(count, 2)) * sd[:, None]
    return pts, sd


def curve_point(t: FloatArray) -> FloatArray:
    """Points (M, 2) of the noise-free curve of :func:`paper_curve` at parameters t (M,)."""
    return np.stack([1.6 * np.cos(t), np.sin(t) * (0.22 + 0.78 * np.cos(t) ** 2)], axis=1)


def closest_on_curve(x: FloatArray, *, samples: int = 20000) -> FloatArray:
    """The nearest of ``samples`` points densely spread along the noise-free curve, for each row of x (M, 2)."""
    from scipy.spatial import cKDTree

    dense = curve_point(np.linspace(0.0, 2 * math.pi, samples, endpoint=False))
    _, nearest = cKDTree(dense).query(x)
    out: FloatArray = dense[nearest]
    return out


def upsampling_steps(
    *, start: int = 40, steps: int = 4, growth: float = 1.6, scale: float = 1.5, k: int = 8, cutoff: float = 3.0
) -> list[fusion.LocalFits]:
    """Fig. 8's sequence: ``start`` samples of the exact curve (even in t), up-sampled ``steps - 1`` times by
    ``growth`` with ``fusion.upsample``, new points moved onto the given curve. Returns the fits of each step."""
    pts = curve_point(np.linspace(0.0, 2 * math.pi, start, endpoint=False))
    fits = [fusion.analyze(pts, scale=scale, k=k, cutoff=cutoff)]
    for _ in range(steps - 1):
        target = round(growth * fits[-1].count)
        result = fusion.upsample(
            fits[-1].points, target=target, project=closest_on_curve, scale=scale, k=k, cutoff=cutoff
        )
        fits.append(result.fits)
    return fits


def write_all(
    out_dir: Path, *, scale: float = 1.5, k: int = 8, cutoff: float = 3.0, progress: Callable[[str], None] | None = None
) -> list[Path]:
    """Write every figure into ``out_dir`` and return their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    jobs: list[tuple[str, Callable[[Path], None]]] = [
        ("fig3-likelihood-2d.png", lambda p: figure_likelihood_2d(p, scale=scale, k=k, cutoff=cutoff)),
        ("fig4-normals-confidence.png", lambda p: figure_confidence_2d(p, scale=scale, k=k, cutoff=cutoff)),
        ("fig5-bunny-slices.png", lambda p: figure_bunny_slices(p, scale=scale, k=k, cutoff=cutoff)),
        ("fig6-noise.png", lambda p: figure_noise(p, scale=scale, k=k, cutoff=cutoff)),
        ("fig7-scale-space.png", lambda p: figure_scale_space(p, k=k, cutoff=cutoff)),
        ("fig8-upsampling.png", lambda p: figure_upsampling(p, scale=scale, k=k, cutoff=cutoff)),
        ("fig10-active-contour.png", lambda p: figure_active_contour(p, scale=scale, k=k, cutoff=cutoff)),
    ]
    written = []
    for name, make in jobs:
        path = out_dir / name
        make(path)
        written.append(path)
        if progress is not None:
            progress(str(path))
    return written


def _bounds(points: FloatArray, margin: float = 0.25) -> tuple[FloatArray, FloatArray]:
    lo, hi = points.min(axis=0), points.max(axis=0)
    pad = margin * float((hi - lo).max())
    return lo - pad, hi + pad


def _grid_maps(fits: fusion.LocalFits, points: FloatArray) -> tuple[fusion.SampledMaps, list[float]]:
    lo, hi = _bounds(points)
    span = hi - lo
    res = (_GRID, max(2, int(_GRID * span[1] / span[0])))
    maps = fusion.maps_on_grid(fits, lower=lo, upper=hi, resolution=res)
    return maps, [float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])]


@contextmanager
def _figure(path: Path, ncols: int, *, width: float = 4.2, height: float = 3.2) -> Iterator[Any]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, ncols, figsize=(width * ncols, height), squeeze=False)
    try:
        yield fig, axes[0]
        fig.tight_layout()
        fig.savefig(path, dpi=110)
    finally:
        plt.close(fig)


def _show(ax: Any, image: FloatArray, extent: list[float], title: str) -> None:
    ax.imshow(image.T, origin="lower", extent=extent, cmap=COLORMAP, interpolation="bilinear")
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_aspect("equal")


def _dots(ax: Any, pts: FloatArray, color: str = "k", size: float = 3.0) -> None:
    ax.scatter(pts[:, 0], pts[:, 1], s=size, c=color, linewidths=0)


def _points_panel(ax: Any, pts: FloatArray, title: str) -> None:
    """A panel of the input points (M, 2) in black, at equal axis scales."""
    _dots(ax, pts)
    ax.set_title(title, fontsize=9)
    ax.set_aspect("equal")


def figure_likelihood_2d(path: Path, *, scale: float, k: int, cutoff: float) -> None:
    """Fig. 3: the 2D likelihood map, and the weighted fitting estimate F_i phi_i of one point."""
    pts, _ = paper_curve()
    fits = fusion.analyze(pts, scale=scale, k=k, cutoff=cutoff)
    maps, extent = _grid_maps(fits, pts)
    i = int(np.argmin(np.abs(pts[:, 0] - 0.6) + np.abs(pts[:, 1] - 0.6)))
    one = _subset(fits, np.array([i]))
    half = 3.5 * float(fits.sigma[i])  # zoom on the point, as the paper's inset
    zoom = fusion.grid_points(pts[i] - half, pts[i] + half, 160)
    single = fusion.likelihood_map(one, zoom.reshape(-1, 2)).reshape(zoom.shape[:2])
    zoom_extent = [float(pts[i, 0] - half), float(pts[i, 0] + half), float(pts[i, 1] - half), float(pts[i, 1] + half)]
    with _figure(path, 3) as (_, axes):
        _points_panel(axes[0], pts, "point set")
        _show(axes[1], maps.likelihood, extent, "likelihood map F_P (Eq. 5)")
        _dots(axes[1], pts, "w", 1.5)
        axes[1].plot(*pts[i], "ws", markerfacecolor="none", markersize=7)
        _show(axes[2], single, zoom_extent, "zoom: weighted estimate F_i phi_i of the boxed point")
        _dots(axes[2], pts, "w", 6.0)


def figure_confidence_2d(path: Path, *, scale: float, k: int, cutoff: float) -> None:
    """Fig. 4: normal estimates and the confidence map C_P (red = high C_P = low confidence)."""
    pts, _ = paper_curve()
    fits = fusion.analyze(pts, scale=scale, k=k, cutoff=cutoff)
    maps, extent = _grid_maps(fits, pts)
    with _figure(path, 2) as (_, axes):
        _dots(axes[0], pts)
        length = 0.6 * float(np.median(fits.spacing)) * 4
        n = fits.normals * length
        axes[0].quiver(
            pts[:, 0],
            pts[:, 1],
            n[:, 0],
            n[:, 1],
            fits.confidence,
            cmap=COLORMAP + "_r",
            angles="xy",
            scale_units="xy",
            scale=1,
            width=0.004,
        )
        axes[0].set_title("normals (colour: 1 - d*lambda, red = low)", fontsize=9)
        axes[0].set_aspect("equal")
        _show(axes[1], maps.confidence, extent, "confidence map C_P (Eq. 6), red = low confidence")
        _dots(axes[1], pts, "w", 1.5)


def figure_noise(path: Path, *, scale: float, k: int, cutoff: float) -> None:
    """Fig. 6: likelihood without and with an identically distributed Gaussian noise model (Eqs. 8-10)."""
    sd = 0.04
    clean, _ = paper_curve(noise=0.0)
    rng = np.random.default_rng(11)
    noisy = clean + rng.normal(size=clean.shape) * sd
    omega = np.broadcast_to(np.eye(2) * sd**2, (len(noisy), 2, 2))
    plain = fusion.analyze(noisy, scale=scale, k=k, cutoff=cutoff)
    aware = fusion.analyze(noisy, scale=scale, k=k, cutoff=cutoff, covariances=omega)
    maps_plain, extent = _grid_maps(plain, noisy)
    maps_aware, _ = _grid_maps(aware, noisy)
    with _figure(path, 3) as (_, axes):
        _points_panel(axes[0], noisy, f"input with Gaussian noise (sd {sd})")
        _show(axes[1], maps_plain.likelihood, extent, "likelihood, noise ignored (Eq. 5)")
        _show(axes[2], maps_aware.likelihood, extent, "expected likelihood with the noise model (Eq. 10)")


def figure_scale_space(path: Path, *, k: int, cutoff: float, scales: tuple[float, ...] = (0.75, 1.5, 3.0)) -> None:
    """Fig. 7: likelihood (top) and confidence (bottom) at several scales, with the 0.1 iso-circles of phi_i."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    pts, _ = paper_curve()
    all_fits = fusion.scale_space(pts, scales, k=k, cutoff=cutoff)
    fig, axes = plt.subplots(2, len(scales), figsize=(4.2 * len(scales), 6.0), squeeze=False)
    try:
        for col, (s, fits) in enumerate(zip(scales, all_fits, strict=True)):
            maps, extent = _grid_maps(fits, pts)
            _show(axes[0][col], maps.likelihood, extent, f"likelihood, scale {s}")
            _show(axes[1][col], maps.confidence, extent, f"confidence map C_P, scale {s}")
            radius = fits.sigma * math.sqrt(math.log(10.0))  # phi_i = 0.1
            for i in range(0, len(pts), 23):
                axes[0][col].add_patch(Circle(pts[i], radius[i], fill=False, color="w", linewidth=0.7))
        fig.tight_layout()
        fig.savefig(path, dpi=110)
    finally:
        plt.close(fig)


def figure_bunny_slices(path: Path, *, scale: float, k: int, cutoff: float) -> None:
    """Fig. 5: a sparse real 3D point set and slices through its 3D likelihood and confidence maps."""
    pts = read_ply_points(sample_path("bunny/bun000-every20th.ply"))
    fits = fusion.analyze(pts, scale=scale, k=k, cutoff=cutoff)
    # The scan looks along z; a vertical plane x = const cuts the surface across, as the paper's slices.
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre = 0.5 * (lo + hi)
    centre[0] = float(np.median(pts[:, 0]))
    extent = 1.2 * float(max(hi[1] - lo[1], hi[2] - lo[2]))
    maps = fusion.maps_on_plane(
        fits, origin=centre, normal=[1.0, 0.0, 0.0], extent=extent, resolution=256, up=[0.0, 1.0, 0.0]
    )
    near = np.abs(pts[:, 0] - centre[0]) < 2 * float(np.median(fits.spacing))
    with _figure(path, 3) as (_, axes):
        axes[0].scatter(pts[:, 0], pts[:, 1], s=1.5, c=pts[:, 2], cmap="gray")
        axes[0].scatter(pts[near, 0], pts[near, 1], s=3, c="r")
        axes[0].set_title(f"bunny scan bun000, {len(pts)} points (red: near the slice)", fontsize=9)
        axes[0].set_aspect("equal")
        for ax, image, title in (
            (axes[1], maps.likelihood, f"likelihood, slice x = {centre[0]:.3f} m"),
            (axes[2], maps.confidence, "confidence map C_P, same slice"),
        ):
            ax.imshow(image, cmap=COLORMAP, interpolation="bilinear")
            ax.set_title(title, fontsize=9)
            ax.set_xticks([])
            ax.set_yticks([])


def figure_upsampling(path: Path, *, scale: float, k: int, cutoff: float) -> None:
    """Fig. 8: successive up-sampling where the confidence is low (top), the confidence map C_P of each (bottom)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    all_fits = upsampling_steps(scale=scale, k=k, cutoff=cutoff)
    fig, axes = plt.subplots(2, len(all_fits), figsize=(3.6 * len(all_fits), 4.4), squeeze=False)
    try:
        for col, fits in enumerate(all_fits):
            maps, extent = _grid_maps(fits, fits.points)
            top = axes[0][col]
            top.scatter(fits.points[:, 0], fits.points[:, 1], s=5, c=fits.variation, cmap=COLORMAP, linewidths=0)
            top.set_xlim(extent[0], extent[1])
            top.set_ylim(extent[2], extent[3])
            top.set_aspect("equal")
            top.set_xticks([])
            top.set_yticks([])
            top.set_title(f"{fits.count} points (colour: lambda_i)", fontsize=9)
            _show(axes[1][col], maps.confidence, extent, "confidence map C_P (Eq. 6), red = low confidence")
        fig.tight_layout()
        fig.savefig(path, dpi=110)
    finally:
        plt.close(fig)


def noisy_curve(*, count: int = 300, noise: float = 0.03, seed: int = 5) -> FloatArray:
    """Fig. 10's input: the curve of :func:`paper_curve`, sampled without its own noise, plus Gaussian noise."""
    clean, _ = paper_curve(count=count, noise=0.0)
    noisy: FloatArray = clean + np.random.default_rng(seed).normal(scale=noise, size=clean.shape)
    return noisy


def active_contour_reconstruction(*, scale: float = 1.5, k: int = 8, cutoff: float = 3.0) -> fusion.CurveReconstruction:
    """Fig. 10's reconstruction: a circle of radius 0.15 in the middle inflated (balloon -0.25) on F_P."""
    return fusion.reconstruct_curve(
        noisy_curve(),
        scale=scale,
        k=k,
        cutoff=cutoff,
        initial=lambda x: np.linalg.norm(x, axis=-1) < 0.15,
        balloon=-0.25,
        iterations=4000,
        record_every=150,
    )


def figure_active_contour(path: Path, *, scale: float, k: int, cutoff: float) -> None:
    """Fig. 10: noisy input, its likelihood map, and the evolving contour from a circle in the middle."""
    pts = noisy_curve()
    result = active_contour_reconstruction(scale=scale, k=k, cutoff=cutoff)
    grid = result.grid
    extent = [float(grid[0, 0, 0]), float(grid[-1, -1, 0]), float(grid[0, 0, 1]), float(grid[-1, -1, 1])]
    with _figure(path, 3) as (_, axes):
        _points_panel(axes[0], pts, f"noisy input, {len(pts)} points")
        _show(axes[1], result.likelihood, extent, "likelihood map F_P (Eq. 5)")
        _show(axes[2], result.likelihood, extent, "geodesic active contour, from the circle in the middle")
        for phi in result.level_set.history:
            for line in fusion.contour_polylines(phi, grid):
                axes[2].plot(line[:, 0], line[:, 1], color="w", linewidth=0.6)
        for line in result.polylines:
            axes[2].plot(line[:, 0], line[:, 1], color="r", linewidth=1.4)


def _subset(fits: fusion.LocalFits, rows: NDArray[np.intp]) -> fusion.LocalFits:
    noise = None if fits.covariances is None else fits.covariances[rows]
    return replace(
        fits,
        points=fits.points[rows],
        spacing=fits.spacing[rows],
        sigma=fits.sigma[rows],
        C=fits.C[rows],
        variation=fits.variation[rows],
        normals=fits.normals[rows],
        confidence=fits.confidence[rows],
        degenerate=fits.degenerate[rows],
        covariances=noise,
    )
