"""Comma-separated vectors in query parameters (a slice's origin and normal, a frame's pose): one regular
expression each, stated in the OpenAPI document and applied by the parser, so the two always agree."""

from __future__ import annotations

import re
from typing import Any

import numpy as np
from fastapi import HTTPException, Query
from numpy.typing import NDArray

# up to 20 digits on either side of the point (repr and %.17g fit) and a 2-digit exponent: always finite, and
# never rounded to 0 unless every digit is 0; a pose's entries may take a 3-digit exponent (its rigidity is checked)
_MANTISSA = r"(?:\d{1,20}(?:\.\d{0,20})?|\.\d{1,20})"
_NONZERO_MANTISSA = r"(?:\d{0,20}[1-9]\d{0,20}(?:\.\d{0,20})?|\d{0,20}\.\d{0,20}[1-9]\d{0,20})"
_NUMBER = rf"[-+]?{_MANTISSA}(?:[eE][-+]?\d{{1,2}})?"
_NONZERO = rf"[-+]?{_NONZERO_MANTISSA}(?:[eE][-+]?\d{{1,2}})?"
_POSE_ENTRY = rf"[-+]?{_MANTISSA}(?:[eE][-+]?\d{{1,3}})?"
_SEP = " *, *"


def _anchored(body: str) -> str:
    return f"^ *{body} *$"


VECTOR3 = _anchored(_SEP.join([_NUMBER] * 3))
NONZERO_VECTOR3 = _anchored(
    "(?:" + "|".join(_SEP.join(_NONZERO if i == j else _NUMBER for j in range(3)) for i in range(3)) + ")"
)
MATRIX4 = _anchored(_SEP.join([_POSE_ENTRY] * 16))


def pattern_query(pattern: str, description: str) -> Any:
    """A query parameter documented with ``pattern`` (checked by :func:`parse_vector`, with its own message)."""
    return Query(description=description, json_schema_extra={"pattern": pattern})


def parse_vector(text: str, pattern: str, count: int, name: str) -> list[float]:
    """The ``count`` numbers of ``text`` when it matches ``pattern`` (one of this module's); 422 otherwise."""
    if re.fullmatch(pattern.strip("^$"), text) is None:
        raise HTTPException(422, f"{name} must be {count} comma-separated finite numbers, got {text[:80]!r}")
    return [float(v) for v in text.split(",")]


def parse_pose(text: str | None) -> NDArray[np.float64] | None:
    """A row-major 4x4 camera-to-world pose from 16 comma-separated numbers (None: no pose)."""
    if text is None:
        return None
    return np.array(parse_vector(text, MATRIX4, 16, "pose")).reshape(4, 4)
