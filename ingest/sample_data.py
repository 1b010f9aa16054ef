"""Paths of the real sample data shipped inside the package (see samples/PROVENANCE.md)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path


def sample_path(name: str) -> Path:
    """Path of a shipped sample, e.g. ``sample_path("bunny/bun000-every20th.ply")``."""
    path = Path(str(resources.files("ingest") / "samples" / name))
    if not path.is_file():
        raise FileNotFoundError(f"no shipped sample {name!r} (looked at {path})")
    return path
