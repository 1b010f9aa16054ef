"""Fuzz the 16-bit depth PNG decoder (ingest.images.decode_depth_png, what POST /sessions/{id}/frames runs on
an image/png body): IngestError / ValueError are its documented refusals, anything else is a crash."""

from __future__ import annotations

import io
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fuzz._harness import main, sample_frames


def one_input(data: bytes) -> None:
    from ingest import IngestError
    from ingest.images import decode_depth_png, depth_units_to_metres

    try:
        raw = decode_depth_png(data, name="fuzz")
        depth_units_to_metres(raw, metres_per_unit=0.001)
    except (IngestError, ValueError):
        pass


def seeds() -> list[bytes]:
    """Real depth frames as 16-bit PNGs, and one 8-bit and one RGB image (refused)."""
    import numpy as np
    from PIL import Image

    from ingest.images import metres_to_depth_units

    out = []
    for frame in sample_frames(2):
        buffer = io.BytesIO()
        Image.fromarray(metres_to_depth_units(frame.depth, metres_per_unit=0.001)).save(buffer, format="PNG")
        out.append(buffer.getvalue())
    for mode in ("L", "RGB"):
        buffer = io.BytesIO()
        Image.new(mode, (8, 6)).save(buffer, format="PNG")
        out.append(buffer.getvalue())
    out.append(np.zeros(4, np.uint8).tobytes())
    return out


if __name__ == "__main__":
    main("png", one_input, seeds, instrument=["ingest.images", "PIL.PngImagePlugin", "PIL.ImageFile"])
