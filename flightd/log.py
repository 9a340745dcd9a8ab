"""structlog set-up: JSON lines when stderr is not a terminal (systemd, CI), readable when it is."""

from __future__ import annotations

import logging
import os
import sys

import structlog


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
