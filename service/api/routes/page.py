"""The operator's live page (``service/web``): ``GET /``, ``GET /view/{id}`` and ``/static``. It is static and
needs no token itself; it asks for one when the API answers 401."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import HTMLResponse

from service.web.vendor import THREE_VERSION, is_vendored

WEB_STATIC = Path(__file__).resolve().parents[2] / "web" / "static"

router = APIRouter(tags=["page"])


@router.get("/", include_in_schema=False)
def live_page() -> HTMLResponse:
    """The operator's live page; it picks a session (the first running one by default)."""
    return page()


@router.get("/view/{session_id}", include_in_schema=False)
def live_page_of(session_id: str) -> HTMLResponse:
    """The live page opened on one session (the page checks that it exists)."""
    return page()


def page() -> HTMLResponse:
    """index.html, or a 503 page saying how to vendor three.js when it is missing."""
    if not is_vendored():
        return HTMLResponse(
            "<!doctype html><title>scanfuse: set-up incomplete</title><h1>scanfuse: the page cannot load</h1>"
            f"<p>Its JavaScript (three.js {THREE_VERSION}) is not vendored into the package. Run <code>make setup"
            "</code> or <code>python -m service.web.vendor</code> (it fetches the pinned npm tarball once), then "
            "reload.</p>",
            status_code=503,
        )
    return HTMLResponse((WEB_STATIC / "index.html").read_text(encoding="utf-8"))
