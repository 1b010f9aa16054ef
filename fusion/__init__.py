"""scanfuse.fusion: the numerical core (numpy + scipy, numba for the fused cloud's cell kernels).

Pauly, Mitra & Guibas 2004, "Uncertainty and Variability in Point Cloud Surface Data":
local fits (Eqs. 3, 7, 8, 11), the likelihood map (Eqs. 2, 4, 5, 9, 10), the confidence map (Eq. 6),
the scale-space of Section 5, the incremental fused cloud with fidelity weights (Sec. 6.2), and the other
applications of Section 6: adaptive re-sampling with incrementally updated fits (Sec. 6.1, Fig. 8), surface
comparison by L(S) (Sec. 6), and reconstruction by geodesic active contours on F_P (Sec. 6.3, Fig. 10).
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the names as mypy sees them; at run time __getattr__ loads each from its module
    from fusion.active_contours import CurveReconstruction as CurveReconstruction
    from fusion.active_contours import LevelSet as LevelSet
    from fusion.active_contours import contour_polylines as contour_polylines
    from fusion.active_contours import geodesic_flow as geodesic_flow
    from fusion.active_contours import initial_contour as initial_contour
    from fusion.active_contours import reconstruct_curve as reconstruct_curve
    from fusion.active_contours import reconstruct_mesh as reconstruct_mesh
    from fusion.active_contours import stopping_function as stopping_function
    from fusion.cloud_maps import cloud_maps as cloud_maps
    from fusion.cloud_maps import cloud_maps_on_grid as cloud_maps_on_grid
    from fusion.cloud_maps import cloud_maps_on_plane as cloud_maps_on_plane
    from fusion.cloud_maps import snapshot_fits as snapshot_fits
    from fusion.comparison import surface_likelihood as surface_likelihood
    from fusion.comparison import surface_quadrature as surface_quadrature
    from fusion.frame_fits import GridFits as GridFits
    from fusion.frame_fits import grid_fits as grid_fits
    from fusion.fused_cloud import CloudSnapshot as CloudSnapshot
    from fusion.fused_cloud import ConfidenceEstimate as ConfidenceEstimate
    from fusion.fused_cloud import FusedCloud as FusedCloud
    from fusion.fused_cloud import IntegrationReport as IntegrationReport
    from fusion.fused_cloud import SurfaceView as SurfaceView
    from fusion.grids import SampledMaps as SampledMaps
    from fusion.grids import grid_points as grid_points
    from fusion.grids import maps_on_grid as maps_on_grid
    from fusion.grids import maps_on_plane as maps_on_plane
    from fusion.grids import plane_points as plane_points
    from fusion.local_fits import LocalFits as LocalFits
    from fusion.local_fits import analyze as analyze
    from fusion.local_fits import estimate_spacing as estimate_spacing
    from fusion.local_fits import scale_space as scale_space
    from fusion.maps import confidence_map as confidence_map
    from fusion.maps import evaluate_maps as evaluate_maps
    from fusion.maps import likelihood_map as likelihood_map
    from fusion.regions import Region as Region
    from fusion.regions import RegionState as RegionState
    from fusion.regions import low_confidence_regions as low_confidence_regions
    from fusion.regions import update_regions as update_regions
    from fusion.registration import RegistrationResult as RegistrationResult
    from fusion.registration import register_frame as register_frame
    from fusion.resampling import IncrementalFits as IncrementalFits
    from fusion.resampling import ResamplingResult as ResamplingResult
    from fusion.resampling import ResamplingStep as ResamplingStep
    from fusion.resampling import downsample as downsample
    from fusion.resampling import upsample as upsample

# Where each public name lives. Loaded on first use (PEP 562), so that importing one module of fusion,
# e.g. fusion.poses from ingest, does not load them all (numba kernels, scikit-image, scipy.ndimage).
_HOMES: dict[str, tuple[str, ...]] = {
    "fusion.active_contours": (
        "CurveReconstruction",
        "LevelSet",
        "contour_polylines",
        "geodesic_flow",
        "initial_contour",
        "reconstruct_curve",
        "reconstruct_mesh",
        "stopping_function",
    ),
    "fusion.cloud_maps": ("cloud_maps", "cloud_maps_on_grid", "cloud_maps_on_plane", "snapshot_fits"),
    "fusion.comparison": ("surface_likelihood", "surface_quadrature"),
    "fusion.frame_fits": ("GridFits", "grid_fits"),
    "fusion.fused_cloud": ("CloudSnapshot", "ConfidenceEstimate", "FusedCloud", "IntegrationReport", "SurfaceView"),
    "fusion.grids": ("SampledMaps", "grid_points", "maps_on_grid", "maps_on_plane", "plane_points"),
    "fusion.local_fits": ("LocalFits", "analyze", "estimate_spacing", "scale_space"),
    "fusion.maps": ("confidence_map", "evaluate_maps", "likelihood_map"),
    "fusion.regions": ("Region", "RegionState", "low_confidence_regions", "update_regions"),
    "fusion.registration": ("RegistrationResult", "register_frame"),
    "fusion.resampling": ("IncrementalFits", "ResamplingResult", "ResamplingStep", "downsample", "upsample"),
}
_HOME_OF = {name: module for module, names in _HOMES.items() for name in names}
__all__ = sorted(_HOME_OF)


def __getattr__(name: str) -> Any:
    home = _HOME_OF.get(name)
    if home is None:
        raise AttributeError(f"module 'fusion' has no attribute {name!r}")
    module = importlib.import_module(home)
    for public in _HOMES[home]:
        globals()[public] = getattr(module, public)
    return globals()[name]


class _Package(types.ModuleType):
    """fusion itself. The import system binds each loaded submodule on its package, and one submodule shares
    its name with a public function (fusion.cloud_maps): the function keeps the name, as when it was imported
    eagerly; the module stays in sys.modules."""

    def __setattr__(self, name: str, value: object) -> None:
        if not (isinstance(value, types.ModuleType) and name in _HOME_OF):
            super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
