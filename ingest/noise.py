"""Per-sensor depth noise models and the ray-aligned covariance they define.

Each model gives, per point, a lateral standard deviation (perpendicular to the viewing ray) and an
axial one: for the *depth* z (stereo, structured light) or for the range along the ray (laser, flag
``axial_along_ray``). ``frame_to_points`` turns a depth sigma into the sigma along the ray (a depth
error at a fixed pixel moves the point along that pixel's ray, by ``sigma_z * range / z``) and
builds the covariance ``Omega_i = R diag(sl^2, sl^2, sa^2) R^T`` whose third axis is the ray: the
per-point noise of the paper's Sec. 4 (Eq. 7-10 take it as Omega_i).

Sources (see docs/NOISE_MODELS.md for the derivations and numbers):
- stereo: z = f b / d, so sigma_z = z^2 sigma_d / (f b) to first order; lateral sigma = z sigma_px / f.
- structured light (Kinect v1): Nguyen, Izadi & Lovell 2012, "Modeling Kinect Sensor Noise for Improved
  3D Reconstruction and Tracking", 3DIMPVT, Eq. 2 (axial) and Eq. 3 (lateral).
- laser triangulation: constant sigmas, as scanners of that class are specified.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, ClassVar, Protocol

import numpy as np
from numpy.typing import NDArray

from fusion._validation import as_positive_float

FloatArray = NDArray[np.float64]

# Stereo defaults. The matching error of a semi-global matcher with sub-pixel interpolation is of the
# order of 0.1 px on textured surfaces (a guess, to be measured per device); quantisation adds
# (1/2^bits)^2/12. Luxonis' accuracy figures (<2 % at 4 m for OAK-D 800P) imply an effective ~0.3 px,
# which includes calibration bias: raise sigma_matching_px for poorly textured scenes.
DEFAULT_STEREO_MATCHING_SIGMA_PX = 0.1
# Lateral: the matching window blurs depth edges over a few pixels; half a pixel is a conservative default.
DEFAULT_STEREO_PIXEL_SIGMA_PX = 0.5
# Nguyen's incidence term diverges at grazing angles (pi/2); beyond 80 degrees the measurements end.
NGUYEN_MAX_INCIDENCE_RAD = math.radians(80.0)


class NoiseModel(Protocol):
    """What ``frame_to_points`` needs from a sensor's noise model."""

    kind: ClassVar[str]
    uses_incidence: ClassVar[bool]
    # True when the axial sigma is along the ray (a range sigma), False when it is a depth (z) sigma.
    axial_along_ray: ClassVar[bool]

    def sigmas(
        self, *, depth: FloatArray, incidence: FloatArray | None, focal_px: float | None
    ) -> tuple[FloatArray, FloatArray]:
        """(sigma_lateral, sigma_depth) in metres for depths (N,) in metres and incidence angles (N,) in rad."""
        ...

    def to_dict(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class StereoNoise:
    """Passive or active stereo: depth from disparity, z = f b / d.

    sigma_z = z^2 sigma_d / (f b) (first-order propagation of the disparity error sigma_d through z = f b / d),
    lateral sigma = z sigma_px / f. ``baseline_m`` must be the *calibrated* baseline.
    """

    kind: ClassVar[str] = "stereo"
    uses_incidence: ClassVar[bool] = False
    axial_along_ray: ClassVar[bool] = False

    baseline_m: float
    sigma_disparity_px: float
    sigma_pixel_px: float = DEFAULT_STEREO_PIXEL_SIGMA_PX

    def __post_init__(self) -> None:
        as_positive_float(self.baseline_m, name="baseline_m")
        as_positive_float(self.sigma_disparity_px, name="sigma_disparity_px")
        as_positive_float(self.sigma_pixel_px, name="sigma_pixel_px")

    @classmethod
    def from_stereo_settings(
        cls,
        *,
        baseline_m: float,
        subpixel: bool,
        fractional_bits: int = 3,
        sigma_matching_px: float = DEFAULT_STEREO_MATCHING_SIGMA_PX,
        sigma_pixel_px: float = DEFAULT_STEREO_PIXEL_SIGMA_PX,
    ) -> StereoNoise:
        """sigma_d from the matcher: sqrt(sigma_matching^2 + q^2 / 12), q = 2^-bits px (1 px without subpixel)."""
        if subpixel and not 3 <= int(fractional_bits) <= 5:
            raise ValueError(f"subpixel fractional bits must be 3, 4 or 5 (DepthAI's range), got {fractional_bits}")
        step = 2.0 ** -int(fractional_bits) if subpixel else 1.0
        sigma_d = math.sqrt(as_positive_float(sigma_matching_px, name="sigma_matching_px") ** 2 + step**2 / 12.0)
        return cls(baseline_m=baseline_m, sigma_disparity_px=sigma_d, sigma_pixel_px=sigma_pixel_px)

    def sigmas(
        self, *, depth: FloatArray, incidence: FloatArray | None, focal_px: float | None
    ) -> tuple[FloatArray, FloatArray]:
        if focal_px is None:
            raise ValueError("the stereo noise model needs the focal length in pixels")
        lateral = depth * (self.sigma_pixel_px / focal_px)
        axial = depth * depth * (self.sigma_disparity_px / (focal_px * self.baseline_m))
        return lateral, axial

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, **asdict(self)}


@dataclass(frozen=True)
class StructuredLightNoise:
    """Kinect-class structured light, Nguyen, Izadi & Lovell 2012.

    sigma_z(z, theta) = a + b (z - z0)^2 + (c / sqrt(z)) theta^2 / (pi/2 - theta)^2      [m, Eq. 2]
    sigma_L(theta)    = (l0 + l1 theta / (pi/2 - theta)) z / f                          [px -> m, Eq. 3]
    with theta the incidence angle between the surface normal and the viewing ray, clipped at 80 degrees.
    Defaults are the paper's fitted values (a = 1.2 mm, b = 1.9 mm/m^2, z0 = 0.4 m, c = 0.1 mm, l0 = 0.8 px,
    l1 = 0.035 px), as also used by InfiniTAM.
    """

    kind: ClassVar[str] = "structured_light"
    uses_incidence: ClassVar[bool] = True
    axial_along_ray: ClassVar[bool] = False

    axial_base_m: float = 0.0012
    axial_quadratic_m: float = 0.0019
    axial_offset_m: float = 0.4
    axial_angle_m: float = 0.0001
    lateral_base_px: float = 0.8
    lateral_angle_px: float = 0.035

    def sigmas(
        self, *, depth: FloatArray, incidence: FloatArray | None, focal_px: float | None
    ) -> tuple[FloatArray, FloatArray]:
        if focal_px is None:
            raise ValueError("the structured-light noise model needs the focal length in pixels")
        theta = np.zeros_like(depth) if incidence is None else np.minimum(incidence, NGUYEN_MAX_INCIDENCE_RAD)
        grazing = theta / (math.pi / 2 - theta)
        axial = (
            self.axial_base_m
            + self.axial_quadratic_m * (depth - self.axial_offset_m) ** 2
            + self.axial_angle_m / np.sqrt(depth) * grazing**2
        )
        lateral = (self.lateral_base_px + self.lateral_angle_px * grazing) * depth / focal_px
        return lateral, axial

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, **asdict(self)}


@dataclass(frozen=True)
class LaserNoise:
    """Laser triangulation: constant sigmas (metres) along the ray and across it, independent of range."""

    kind: ClassVar[str] = "laser"
    uses_incidence: ClassVar[bool] = False
    axial_along_ray: ClassVar[bool] = True

    sigma_axial_m: float
    sigma_lateral_m: float

    def __post_init__(self) -> None:
        as_positive_float(self.sigma_axial_m, name="sigma_axial_m")
        as_positive_float(self.sigma_lateral_m, name="sigma_lateral_m")

    def sigmas(
        self, *, depth: FloatArray, incidence: FloatArray | None, focal_px: float | None
    ) -> tuple[FloatArray, FloatArray]:
        return np.full_like(depth, self.sigma_lateral_m), np.full_like(depth, self.sigma_axial_m)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, **asdict(self)}


NOISE_MODELS: dict[str, type[StereoNoise] | type[StructuredLightNoise] | type[LaserNoise]] = {
    model.kind: model for model in (StereoNoise, StructuredLightNoise, LaserNoise)
}


def noise_model_from_dict(data: dict[str, Any]) -> NoiseModel:
    """Inverse of ``model.to_dict()``; raises ValueError naming the unknown kind or bad field."""
    if not isinstance(data, dict) or "kind" not in data:
        raise ValueError(f"a noise model must be a mapping with a 'kind' key, got {data!r}")
    fields = dict(data)
    kind = fields.pop("kind")
    if kind not in NOISE_MODELS:
        raise ValueError(f"unknown noise model kind {kind!r}; known: {', '.join(sorted(NOISE_MODELS))}")
    try:
        model: NoiseModel = NOISE_MODELS[kind](**fields)
    except TypeError as exc:
        raise ValueError(f"bad fields for the {kind} noise model: {exc}") from None
    return model


def ray_aligned_covariances(*, rays: FloatArray, sigma_lateral: FloatArray, sigma_axial: FloatArray) -> FloatArray:
    """Covariances (N, 3, 3) diagonal in a frame whose third axis is each unit ray (N, 3).

    R diag(sl^2, sl^2, sa^2) R^T with R e3 = r equals sl^2 I + (sa^2 - sl^2) r r^T: no per-point rotation
    has to be built, and the result is symmetric positive definite whenever both sigmas are positive.
    """
    lateral_var = sigma_lateral * sigma_lateral
    excess = sigma_axial * sigma_axial - lateral_var
    cov = rays[:, :, None] * (rays[:, None, :] * excess[:, None, None])
    diagonal = cov.reshape(len(rays), 9)[:, ::4]
    diagonal += lateral_var[:, None]
    return cov


def depth_sigmas(noise: NoiseModel, *, depth: NDArray[np.float32], focal_px: float) -> NDArray[np.float32]:
    """(H, W) float32: the sensor's axial sigma (metres) at each pixel of a depth image (H, W) in metres, at
    frontal incidence (what tracking weighs a pixel's residual by); 0 where there is no measurement."""
    values = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(values) & (values > 0)
    _, axial = noise.sigmas(depth=np.where(valid, values, 1.0), incidence=None, focal_px=float(focal_px))
    return np.where(valid, axial, 0.0).astype(np.float32)
