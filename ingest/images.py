"""16-bit depth PNGs (Kinect-class datasets) -> uint16 arrays -> float32 metres."""

from __future__ import annotations

import io
import warnings
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from PIL import Image, UnidentifiedImageError

from fusion._validation import as_positive_float
from ingest._kernels import depth_codes
from ingest.errors import DatasetError

# The raw code Kinect-class sensors write for "saturated / too far"; it becomes +inf, not a distance.
SATURATED_CODE = 65535
_SIXTEEN_BIT_MODES = ("I;16", "I;16L", "I;16B", "I;16N")
# Larger images are refused before decoding: a few kilobytes of PNG can declare 150 million pixels (300 MB
# decoded) below Pillow's own bomb limit; depth sensors stay far below 4096 x 4096.
MAX_DEPTH_PIXELS = 4096 * 4096


def read_depth_png(path: str | Path) -> NDArray[np.uint16]:
    """The (H, W) uint16 pixels of a 16-bit single-channel image (PNG, or any format Pillow reads).

    Raises DatasetError naming the file when it is missing, not an image, truncated or corrupt, or not
    16-bit single-channel (an 8-bit or colour image is not raw depth).
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: depth image does not exist")
    return _decode_depth(path, str(path))


def decode_depth_png(data: bytes, *, name: str = "request body") -> NDArray[np.uint16]:
    """:func:`read_depth_png` of an image held in memory (e.g. an HTTP body); errors name ``name``."""
    return _decode_depth(io.BytesIO(data), name, formats=("PNG",))


def _decode_depth(source: Path | io.BytesIO, name: str, formats: tuple[str, ...] | None = None) -> NDArray[np.uint16]:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)  # refused, not decoded with a warning
            # a broken animation chunk: Pillow decodes the PNG's default image, which is what is wanted
            warnings.filterwarnings("ignore", message="Invalid APNG", category=UserWarning)
            with Image.open(source, formats=formats) as image:
                width, height = image.size
                if width * height > MAX_DEPTH_PIXELS:
                    raise DatasetError(
                        f"{name}: a {width}x{height} image is larger than a depth frame may be "
                        f"({MAX_DEPTH_PIXELS} pixels); refused before decoding"
                    )
                image.load()
                mode, image_format = image.mode, image.format
                pixels = np.asarray(image)
    except FileNotFoundError:
        raise DatasetError(f"{name}: depth image does not exist") from None
    except UnidentifiedImageError:
        raise DatasetError(f"{name}: not an image file Pillow can identify (corrupt or wrong format)") from None
    except (
        OSError,
        SyntaxError,
        ValueError,
        EOFError,
        Image.DecompressionBombError,
        Image.DecompressionBombWarning,
    ) as exc:
        # Truncated data, a bad checksum or a broken chunk surface as any of these, depending on the decoder.
        raise DatasetError(f"{name}: cannot decode the depth image: {exc}") from None
    if mode in _SIXTEEN_BIT_MODES:
        pass
    elif mode == "I" and image_format == "PNG":
        # PNG has no 32-bit grey; Pillow versions that open 16-bit grey PNGs as mode "I" still hold 16-bit data.
        if pixels.size and (pixels.min() < 0 or pixels.max() > np.iinfo(np.uint16).max):
            raise DatasetError(f"{name}: 16-bit PNG decoded to values outside 0..65535")
    else:
        bands = len(mode) if mode in ("RGB", "RGBA", "LA", "CMYK", "YCbCr") else 1
        kind = f"{bands}-channel" if bands > 1 else "single-channel but not 16-bit"
        raise DatasetError(
            f"{name}: not a 16-bit single-channel depth image (Pillow mode {mode!r}, {kind}); "
            "raw depth must be stored as 16-bit grey"
        )
    if pixels.ndim != 2:
        raise DatasetError(f"{name}: expected a single-channel image, got pixel array shape {pixels.shape}")
    # astype also turns big-endian (I;16B) data into native byte order.
    return pixels.astype(np.uint16)


def depth_units_to_metres(raw: NDArray[np.uint16], *, metres_per_unit: float) -> NDArray[np.float32]:
    """(H, W) raw depth codes -> (H, W) float32 metres: 0 stays 0 (no measurement), 65535 -> +inf (saturated).

    Other codes are multiplied by ``metres_per_unit`` (0.001 for millimetre PNGs, 1/5000 for TUM RGB-D) in
    float64 and rounded once to float32.
    """
    if not isinstance(raw, np.ndarray) or raw.dtype != np.uint16 or raw.ndim != 2:
        found = f"{getattr(raw, 'dtype', type(raw).__name__)} {getattr(raw, 'shape', '')}"
        raise ValueError(f"raw depth must be a (H, W) uint16 array, got {found}")
    scale = as_positive_float(metres_per_unit, name="metres_per_unit")
    metres = (raw * scale).astype(np.float32)
    metres[raw == SATURATED_CODE] = np.inf
    return metres


def metres_to_depth_units(depth: NDArray[np.float32], *, metres_per_unit: float) -> NDArray[np.uint16]:
    """Inverse of ``depth_units_to_metres``: (H, W) float32 metres -> (H, W) uint16 codes, each depth divided by
    ``metres_per_unit`` in float64 and rounded (halves to even); NaN, 0 and negative depths -> 0, +-inf and depths
    beyond the range -> 65535. One compiled pass (``ingest._kernels.depth_codes``): the journal does this for
    every frame (0.7-3 ms with numpy's temporaries at 640x480, 0.08 ms so)."""
    if not isinstance(depth, np.ndarray) or depth.dtype != np.float32 or depth.ndim != 2:
        found = f"{getattr(depth, 'dtype', type(depth).__name__)} {getattr(depth, 'shape', '')}"
        raise ValueError(f"depth must be a (H, W) float32 array in metres, got {found}")
    scale = as_positive_float(metres_per_unit, name="metres_per_unit")
    return depth_codes(np.ascontiguousarray(depth), scale, SATURATED_CODE)
