"""Scan sessions of the server: one fusion worker thread per session (``session``), all of them by id and
station (``manager``); their files on disk are ``service.storage``'s. HTTP-free: the routes translate these
errors into status codes."""

from service.sessions.limits import QuotaExceeded, SessionLimits, StationBusy
from service.sessions.manager import SessionManager
from service.sessions.session import Session, SessionBusy, SessionClosed, SessionNotFound
from service.storage.journal import JournalError, JournalFull

__all__ = [
    "JournalError",
    "JournalFull",
    "QuotaExceeded",
    "Session",
    "SessionBusy",
    "SessionClosed",
    "SessionLimits",
    "SessionManager",
    "SessionNotFound",
    "StationBusy",
]
