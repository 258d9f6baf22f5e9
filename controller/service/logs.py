"""Structured logs of the service: structlog, one JSON object per line (start-up,
real-time set-up, state changes, faults, commands, overrun summaries). Never called
from the tick: the service logs between ticks, after write()."""

from __future__ import annotations

import datetime
import json
import logging
import sys
import time
from typing import IO, Any

import msgpack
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
    route_stdlib_logging()
    return out


class _ToStructlog(logging.Handler):
    """The libraries' stdlib log records (python-can, canopen) as our JSON lines, with
    their logger's name: before, they reached stderr as bare text between the JSON
    lines ("Transfer aborted by client with code 0x05040000")."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            name = record.levelname.lower()
            log = structlog.get_logger("nctf.lib")
            getattr(log, name if name in _LEVELS else "warning")(record.getMessage(), logger=record.name)
        except Exception:  # noqa: BLE001 - a log record must never raise into its library
            pass


def route_stdlib_logging() -> None:
    """Warnings and errors of the libraries through structlog (configure() calls it).
    python-can's socketcand warns "Got incomplete message => waiting for more data" each
    time TCP splits a frame, which is normal: its logger is set to errors only (a
    review counted 144 such lines in one start-up)."""
    root = logging.getLogger()
    for h in [h for h in root.handlers if isinstance(h, _ToStructlog)]:
        root.removeHandler(h)
    root.addHandler(_ToStructlog(level=logging.WARNING))
    if root.level == logging.NOTSET or root.level > logging.WARNING:
        root.setLevel(logging.WARNING)
    logging.getLogger("can.socketcand").setLevel(logging.ERROR)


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


# -- the core's log lines: packed in the core, rendered by the front-end -------------------------
def _unix_time(_logger: Any, _name: str, event: dict[str, Any]) -> dict[str, Any]:
    event["ts"] = time.time()
    return event


def _pack(_logger: Any, _name: str, event: dict[str, Any]) -> bytes:
    return msgpack.packb(event, use_bin_type=True, default=_default)


#: the core process's processors: a msgpack map with a float unix time, a third of the
#: cost of rendering JSON and an ISO time there (~26 against ~59 us, cold, on the CI VM);
#: the front-end renders it (render_packed) as every other line
CORE_PROCESSORS = [structlog.processors.add_log_level, _unix_time, structlog.processors.format_exc_info, _pack]


def render_packed(packed: bytes) -> str:
    """A core log line (CORE_PROCESSORS) -> the JSON line PROCESSORS would have written."""
    try:
        event = msgpack.unpackb(packed, raw=False)
        ts = event.pop("ts")
        event["timestamp"] = datetime.datetime.fromtimestamp(ts, datetime.timezone.utc).isoformat().replace(
            "+00:00", "Z")
        return json.dumps(event, default=_default)
    except Exception as exc:  # noqa: BLE001 - say what arrived rather than lose it
        return json.dumps({"event": "core_log_unreadable", "level": "error", "error": repr(exc),
                           "bytes": packed[:200].hex()})
