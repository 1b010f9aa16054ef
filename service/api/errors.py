"""One error model for every answer over 399: ``{"detail": str}`` (``service.api.schemas.ErrorBody``), request
validation failures with their fields in ``errors``; the OpenAPI ``responses`` that document them; and 405
answers whose ``Allow`` names every method of the path, whichever route matched first."""

from __future__ import annotations

import re
from collections.abc import Iterable
from typing import Any, cast

from fastapi import APIRouter, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Route

from service.api.schemas import BINARY, ErrorBody, ValidationIssue

ERROR_DESCRIPTIONS = {
    400: "the body is not well-formed (e.g. not JSON)",
    401: "missing or unknown bearer token",
    403: "not allowed: a source path outside the allowed source folders",
    404: "no such resource, or another station's",
    408: "the request body did not arrive within the deadline",
    409: "the resource is in the wrong state for this (see detail); Retry-After when it will change",
    410: "gone: the job was cancelled or the server stopped before it ended (submit it again)",
    413: "the request body exceeds the size limit",
    415: "unsupported Content-Type",
    422: "the request is invalid (detail says why; errors lists the fields when they failed validation)",
    429: "too busy for this now: retry after Retry-After seconds",
    500: "the server failed (detail says how)",
    503: "temporarily unavailable: retry after Retry-After seconds",
    507: "the data disk is full: nothing was stored, send it again later",
}
BODY_ERRORS = (400, 408, 413, 422)  # of any route that reads a body (service.deadlines and the JSON parser)


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries for ``codes``, each with the :class:`ErrorBody` schema."""
    return {code: {"model": ErrorBody, "description": ERROR_DESCRIPTIONS[code]} for code in sorted(set(codes))}


def with_binary_forms(
    description: str, media_types: tuple[str, ...], *codes: int, headers: dict[str, Any] | None = None
) -> dict[int | str, dict[str, Any]]:
    """``responses`` of a route whose 200 answer also comes as raw bytes of ``media_types`` (beside its JSON
    model), with ``headers``, and the errors ``codes``."""
    ok = {"description": description, "content": dict.fromkeys(media_types, BINARY), "headers": headers or {}}
    return {200: ok, **error_responses(*codes)}


def validation_detail(errors: list[dict[str, Any]]) -> str:
    """One sentence naming every field at fault: ``body.source.kind: Input should be ...; query.fx: ...``."""
    return "; ".join(f"{'.'.join(str(part) for part in e['loc'])}: {e['msg']}" for e in errors)


async def _validation_failed(request: Request, exc: Exception) -> JSONResponse:
    errors = [dict(e) for e in cast(RequestValidationError, exc).errors()]  # registered for this type only
    issues = [ValidationIssue(loc=list(e["loc"]), msg=str(e["msg"]), type=str(e["type"])) for e in errors]
    body = ErrorBody(detail=validation_detail(errors), errors=issues)
    return JSONResponse(body.model_dump(mode="json"), status_code=422)


async def _http_error(request: Request, error: Exception) -> JSONResponse:
    exc = cast(StarletteHTTPException, error)  # registered for this type only
    headers = dict(exc.headers or {})
    if exc.status_code == 405:
        headers["Allow"] = ", ".join(allowed_methods(request))
    body = ErrorBody(detail=str(exc.detail))
    return JSONResponse(body.model_dump(mode="json", exclude_none=True), status_code=exc.status_code, headers=headers)


def allowed_methods(request: Request) -> list[str]:
    """The methods of every HTTP route whose path matches the request's."""
    path = request.scope.get("path", "")
    table: list[tuple[re.Pattern[str], set[str]]] = request.app.state.allow_table
    return sorted({method for pattern, methods in table if pattern.match(path) for method in methods})


def install_error_handlers(app: FastAPI, routers: Iterable[APIRouter]) -> None:
    """The error model's handlers on ``app``, with the methods of each path of ``routers``' routes (for Allow)."""
    routes = [*app.router.routes, *(route for router in routers for route in router.routes)]
    app.state.allow_table = [(r.path_regex, set(r.methods)) for r in routes if isinstance(r, Route) and r.methods]
    app.add_exception_handler(RequestValidationError, _validation_failed)
    app.add_exception_handler(StarletteHTTPException, _http_error)
