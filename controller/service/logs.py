"""Structured logs of the service: structlog, one JSON object per line (start-up,
real-time set-up, state changes, faults, commands, overrun summaries). Never called
from the tick: the service logs between ticks, after write()."""

from __future__ import annotations

import logging
import sys
from typing import IO, Any

import structlog

LEVELS = _LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}


def configure(level: str = "info", file: str = "", stream: IO[str] | None = None) -> IO[str]:
    """JSON lines to `file` (appended), or to `stream`, or to stderr. Returns the stream."""
    out: IO[str]
    if file:
        out = open(file, "a", buffering=1, encoding="utf-8")  # noqa: SIM115 - lives as long as the process
    else:
        out = stream if stream is not None else sys.stderr
    structlog.configure(
        processors=[
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.format_exc_info,
            structlog.processors.JSONRenderer(default=_default),
        ],
        wrapper_class=structlog.make_filtering_bound_logger(_LEVELS[level]),
        logger_factory=structlog.WriteLoggerFactory(file=out),
        cache_logger_on_first_use=False,
    )
    return out


def _default(obj: Any) -> Any:
    if isinstance(obj, bytes):
        return obj.hex()
    return repr(obj)


def get(name: str = "nctf") -> Any:
    return structlog.get_logger(name)


def logger_to(stream: IO[str], level: str = "info") -> Any:
    """A JSON-lines logger bound to its own stream (tests; several services in one process)."""
    return structlog.wrap_logger(
        structlog.WriteLogger(stream),
        processors=[structlog.processors.add_log_level, structlog.processors.TimeStamper(fmt="iso", utc=True),
                    structlog.processors.format_exc_info, structlog.processors.JSONRenderer(default=_default)],
        wrapper_class=structlog.make_filtering_bound_logger(_LEVELS[level]),
    )


#: the processors of every JSON-lines logger here
PROCESSORS = [structlog.processors.add_log_level, structlog.processors.TimeStamper(fmt="iso", utc=True),
              structlog.processors.format_exc_info, structlog.processors.JSONRenderer(default=_default)]

