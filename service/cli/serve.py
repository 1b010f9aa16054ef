"""``scanfuse serve``: the HTTP API on uvicorn, by default with a session replaying the shipped recording."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from service.cli.common import Commands, fail

if TYPE_CHECKING:
    from service.settings import Settings

NAME = "scanfuse serve"


def add_parser(commands: Commands) -> None:
    parser = commands.add_parser("serve", help="run the HTTP API (uvicorn); a default session replays the recording")
    parser.add_argument("--host", default=None, help="address to bind (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=None, help="port (default 8000)")
    parser.add_argument("--no-default-session", action="store_true", help="start with no session")
    parser.add_argument(
        "--source", nargs="+", metavar="ARG", default=None,
        help="the default session: 'recording [PATH]' (default: the shipped recording, looping) or 'oak'",
    )  # fmt: skip
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from service.api import create_app
    from service.deadlines import header_deadline_protocol
    from service.settings import Settings, station_tokens

    settings = _with_flags(Settings(), args)
    if settings is None:
        return fail(NAME, "--source takes 'recording [PATH]' or 'oak'", 2)
    host = args.host or settings.server.host
    port = args.port or settings.server.port
    try:
        tokens = station_tokens(settings)
    except ValueError as exc:
        return fail(NAME, str(exc), 2)
    if not tokens and not _is_loopback(host):
        return fail(
            NAME,
            f"refusing to bind {host} without station tokens; set SCANFUSE_TOKENS='station=token,...' or bind "
            "127.0.0.1",
            2,
        )
    uvicorn.run(
        create_app(settings),
        host=host,
        port=port,
        log_level="warning",
        http=header_deadline_protocol(settings.server.header_timeout_s),  # slowloris: headers have a deadline
        ws_per_message_deflate=settings.server.ws_compression,
    )
    return 0


def _with_flags(settings: Settings, args: argparse.Namespace) -> Settings | None:
    """``settings`` with --no-default-session and --source applied; None when --source is malformed."""
    from pathlib import Path

    updates: dict[str, object] = {}
    if args.no_default_session:
        updates["default_session"] = False
    if args.source:
        kind, *rest = args.source
        if kind not in ("recording", "oak") or len(rest) > 1 or (kind == "oak" and rest):
            return None
        updates["source"] = kind
        if rest:
            updates["recording"] = Path(rest[0])
    if not updates:
        return settings
    return settings.model_copy(update={"server": settings.server.model_copy(update=updates)})


def _is_loopback(host: str) -> bool:
    import ipaddress

    try:
        return host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:  # a name other than localhost
        return False
