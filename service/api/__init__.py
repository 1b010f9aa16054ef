"""The HTTP API: ``create_app(settings)`` (``service.api.app``), its dependencies, schemas and routes."""

from __future__ import annotations

from service.api.app import create_app

__all__ = ["create_app"]
