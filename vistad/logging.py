"""structlog set-up: one processor chain; JSON when stdout is not a TTY (systemd, pipes),
a console renderer on a TTY. The session id is bound once per run and the frame sequence per
frame through contextvars. Per-frame events go out at debug; state changes, milestone changes,
commands and the once-a-second summary at info."""

from __future__ import annotations

import logging as _stdlib_logging
import sys
import uuid

import structlog

_LEVELS = {"debug": 10, "info": 20, "warning": 30, "error": 40}


def configure(level: str = "info", fmt: str = "auto", stream=None) -> None:
    stream = stream or sys.stderr
    use_json = fmt == "json" or (fmt == "auto" and not stream.isatty())
    processors = [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
        structlog.processors.StackInfoRenderer(),
        structlog.processors.format_exc_info if use_json else structlog.dev.set_exc_info,
    ]
    renderer = structlog.processors.JSONRenderer() if use_json else structlog.dev.ConsoleRenderer(colors=stream.isatty())
    structlog.configure(
        processors=[*processors, renderer],
        wrapper_class=structlog.make_filtering_bound_logger(_LEVELS.get(level, 20)),
        logger_factory=structlog.PrintLoggerFactory(file=stream),
        cache_logger_on_first_use=False,
    )
    _stdlib_logging.basicConfig(level=max(_LEVELS.get(level, 20), 30), stream=stream)


def new_session_id() -> str:
    return uuid.uuid4().hex[:12]


def bind_session(session_id: str) -> None:
    structlog.contextvars.bind_contextvars(session=session_id)


def current_session() -> str | None:
    """The session id bound for this run (``bind_session``), or None outside a run."""
    value = structlog.contextvars.get_contextvars().get("session")
    return str(value) if value else None


def bind_frame(seq: int) -> None:
    structlog.contextvars.bind_contextvars(frame=seq)
