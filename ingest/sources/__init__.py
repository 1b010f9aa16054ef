"""Frame sources by name. A source is one module that registers a factory with ``@register_source``.

``open_source(kind, **options)`` returns an iterable of frames (``DepthFrame`` or, for scanners that are
not pinhole cameras, ``PointSetFrame``). Sources that hold resources (a device, an open file) are also
context managers; iterating to the end releases them.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable
from typing import Any

from ingest.frames import Frame

SourceFactory = Callable[..., Iterable[Frame]]

_FACTORIES: dict[str, SourceFactory] = {}
# Built-in sources are imported on first use, so `import ingest` does not load depthai.
_BUILTIN_MODULES = {
    "oak": "ingest.sources.oak",
    "recording": "ingest.sources.recording",
    "dataset": "ingest.sources.dataset",
    "synthetic": "ingest.sources.synthetic",
    "simulated": "ingest.sources.simulated",
}


def register_source(kind: str) -> Callable[[SourceFactory], SourceFactory]:
    """Decorator: make ``factory(**options)`` available as ``open_source(kind, **options)``."""

    def decorate(factory: SourceFactory) -> SourceFactory:
        _FACTORIES[kind] = factory
        return factory

    return decorate


def source_kinds() -> list[str]:
    """Names accepted by ``open_source``."""
    return sorted(set(_FACTORIES) | set(_BUILTIN_MODULES))


def open_source(kind: str, **options: Any) -> Iterable[Frame]:
    """Frames from the source ``kind`` (oak, recording, dataset, synthetic, simulated); options go to its factory."""
    if kind not in _FACTORIES and kind in _BUILTIN_MODULES:
        importlib.import_module(_BUILTIN_MODULES[kind])
    if kind not in _FACTORIES:
        raise ValueError(f"unknown source kind {kind!r}; known: {', '.join(source_kinds())}")
    try:
        return _FACTORIES[kind](**options)
    except TypeError as exc:
        # A misspelt option should say which source rejected it, not print a bare signature error.
        if "unexpected keyword argument" in str(exc) or "missing" in str(exc):
            raise ValueError(f"source {kind!r}: {exc}") from None
        raise
