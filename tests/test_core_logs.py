"""The core's log lines are packed in the core (logs.CORE_PROCESSORS: msgpack, a unix
time) and rendered by the front-end (logs.render_packed) into the JSON line every other
logger writes: same keys, same values, an ISO UTC timestamp. What cannot be read
becomes a line that says so, never an exception in the front-end."""

from __future__ import annotations

import datetime
import io
import json

import structlog

from controller.service import logs


class _Keep:
    def msg(self, m):
        self.last = m
    info = warning = error = msg


def _line(processors, **kw):
    w = _Keep()
    structlog.wrap_logger(w, processors=processors,
                          wrapper_class=structlog.make_filtering_bound_logger(20)).bind(process="core").info(
        "command", **kw)
    return w.last


def test_a_packed_line_renders_as_the_json_line():
    kw = {"cmd": "move", "id": 3, "target": 1e-3, "v_max": 0.01, "blob": b"\x01\x02", "nested": {"a": [1, 2]}}
    packed = _line(logs.CORE_PROCESSORS, **kw)
    assert isinstance(packed, bytes)
    got = json.loads(logs.render_packed(packed))
    want = json.loads(_line(logs.PROCESSORS, **kw))
    assert list(got) == list(want)                       # same keys in the same order
    t_got = datetime.datetime.fromisoformat(got.pop("timestamp").replace("Z", "+00:00"))
    t_want = datetime.datetime.fromisoformat(want.pop("timestamp").replace("Z", "+00:00"))
    assert t_got.tzinfo is not None and abs((t_got - t_want).total_seconds()) < 1.0
    assert got == want and got["blob"] == "0102" and got["level"] == "info"


def test_an_unreadable_core_line_is_said_not_raised():
    out = json.loads(logs.render_packed(b"\xc1garbage"))
    assert out["event"] == "core_log_unreadable" and out["level"] == "error" and out["bytes"].startswith("c1")


def test_the_core_writer_renders_itself_when_no_front_end_takes_the_line():
    from controller.service.core import CoreLogWriter

    class NoFront:
        def send_log(self, packed):
            return False                                  # the channel full, or before the loop
    stream = io.StringIO()
    w = CoreLogWriter(NoFront(), stream)
    log = structlog.wrap_logger(w, processors=logs.CORE_PROCESSORS,
                                wrapper_class=structlog.make_filtering_bound_logger(20))
    log.warning("final_state", state="inactive", current_a=0.0)
    line = json.loads(stream.getvalue())
    assert line["event"] == "final_state" and line["current_a"] == 0.0 and line["timestamp"].endswith("Z")


def test_library_log_records_become_json_lines_and_socketcand_fragments_are_quiet():
    import io
    import json
    import logging
    from controller.service import logs
    buf = io.StringIO()
    logs.configure("info", stream=buf)
    logging.getLogger("canopen.sdo.client").warning("Transfer aborted by client with code 0x%08X", 0x05040000)
    logging.getLogger("can.socketcand").warning("Got incomplete message => waiting for more data")
    lines = [json.loads(ln) for ln in buf.getvalue().splitlines()]
    assert lines == [{"logger": "canopen.sdo.client", "event": "Transfer aborted by client with code 0x05040000",
                      "level": "warning", "timestamp": lines[0]["timestamp"]}]
