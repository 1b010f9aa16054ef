"""scanfuse.fusion: the numerical core (numpy + scipy, numba for the fused cloud's cell kernels).

Pauly, Mitra & Guibas 2004, "Uncertainty and Variability in Point Cloud Surface Data":
local fits (Eqs. 3, 7, 8, 11), the likelihood map (Eqs. 2, 4, 5, 9, 10), the confidence map (Eq. 6),
the scale-space of Section 5, the incremental fused cloud with fidelity weights (Sec. 6.2), and the other
applications of Section 6: adaptive re-sampling with incrementally updated fits (Sec. 6.1, Fig. 8), surface
comparison by L(S) (Sec. 6), and reconstruction by geodesic active contours on F_P (Sec. 6.3, Fig. 10).
"""

from fusion.active_contours import (
    CurveReconstruction,
    LevelSet,
    contour_polylines,
    geodesic_flow,
    initial_contour,
    reconstruct_curve,
    reconstruct_mesh,
    stopping_function,
)
from fusion.cloud_maps import cloud_maps, cloud_maps_on_grid, cloud_maps_on_plane, snapshot_fits
from fusion.comparison import surface_likelihood, surface_quadrature
from fusion.fused_cloud import CloudSnapshot, FusedCloud, IntegrationReport
from fusion.grids import SampledMaps, grid_points, maps_on_grid, maps_on_plane, plane_points
from fusion.local_fits import LocalFits, analyze, estimate_spacing, scale_space
from fusion.maps import confidence_map, evaluate_maps, likelihood_map
from fusion.regions import Region, low_confidence_regions
from fusion.registration import RegistrationResult, register_frame
from fusion.resampling import IncrementalFits, ResamplingResult, ResamplingStep, downsample, upsample

__all__ = [
    "CloudSnapshot",
    "CurveReconstruction",
    "FusedCloud",
    "IncrementalFits",
    "IntegrationReport",
    "LevelSet",
    "LocalFits",
    "Region",
    "RegistrationResult",
    "ResamplingResult",
    "ResamplingStep",
    "SampledMaps",
    "analyze",
    "cloud_maps",
    "cloud_maps_on_grid",
    "cloud_maps_on_plane",
    "confidence_map",
    "contour_polylines",
    "downsample",
    "estimate_spacing",
    "evaluate_maps",
    "geodesic_flow",
    "grid_points",
    "initial_contour",
    "likelihood_map",
    "low_confidence_regions",
    "maps_on_grid",
    "maps_on_plane",
    "plane_points",
    "reconstruct_curve",
    "reconstruct_mesh",
    "register_frame",
    "scale_space",
    "snapshot_fits",
    "stopping_function",
    "surface_likelihood",
    "surface_quadrature",
    "upsample",
]
