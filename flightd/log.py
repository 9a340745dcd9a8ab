"""structlog set-up: JSON lines when stderr is not a terminal (systemd, CI), readable when it is."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from collections.abc import Callable
from typing import Any

import structlog

# Where each log event also goes (the recorder's /log channel); None: nowhere. One per process,
# set by the recorder while it runs: the process's structlog configuration is global too.
_event_sink: Callable[[dict[str, Any]], None] | None = None


def set_event_sink(sink: Callable[[dict[str, Any]], None] | None) -> None:
    global _event_sink
    _event_sink = sink


def _forward(_logger: Any, _method: str, event: dict[str, Any]) -> dict[str, Any]:
    sink = _event_sink
    if sink is not None:
        with contextlib.suppress(Exception):  # a recorder fault must never break logging
            sink(dict(event))
    return event


def configure_logging(level: str = "info", *, json: bool | None = None, component: str = "flightd") -> None:
    """Configure structlog once for the process.

    `json=None` picks JSON unless stderr is a TTY; FLIGHTD_LOG_JSON=1/0 overrides.
    """
    env = os.environ.get("FLIGHTD_LOG_JSON")
    if env is not None:
        json = env not in ("0", "false", "no")
    if json is None:
        json = not sys.stderr.isatty()
    lvl = getattr(logging, level.upper(), logging.INFO)
    processors: list[structlog.types.Processor] = [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
        _forward,
    ]
    renderer: structlog.types.Processor
    if json:
        processors.append(structlog.processors.format_exc_info)
        renderer = structlog.processors.JSONRenderer()
    else:
        renderer = structlog.dev.ConsoleRenderer(colors=sys.stderr.isatty())
    structlog.configure(
        processors=[*processors, renderer],
        wrapper_class=structlog.make_filtering_bound_logger(lvl),
        logger_factory=structlog.PrintLoggerFactory(file=sys.stderr),
        cache_logger_on_first_use=False,
    )
    structlog.contextvars.bind_contextvars(component=component)


def get_logger(name: str) -> structlog.stdlib.BoundLogger:
    return structlog.get_logger(name)  # type: ignore[no-any-return]
