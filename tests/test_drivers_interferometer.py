"""Interferometer driver against a pty with a scripted axis board: good frames, garbage,
bad crc, a skipped sequence number, beam loss, silence, late answers; and the framing
(crc8, int48, resynchronising parser) on its own."""

from __future__ import annotations

import os
import pty
import select
import threading
import time
import tty

import pytest
from hypothesis import given, settings, strategies as st

from drivers.config import InterferometerConfig
from drivers.interferometer import Interferometer
from drivers.interferometer_framing import (
    ST_BEAM_OK, ST_GLITCH, FrameParser, crc8, decode_count, encode_position,
)
from hal.errors import FAULT_BEAM, FAULT_NONE, FAULT_SENSOR, HalError

M_PER_COUNT = 632.9914e-9 / 512.0


# -- framing ------------------------------------------------------------------------------
def test_crc8_check_value():
    # CRC-8 poly 0x07 init 0 (CRC-8/SMBUS): the catalogue check value of "123456789"
    assert crc8(b"123456789") == 0xF4


def test_position_frame_layout_by_hand():
    frame = encode_position(0x12, 0x0000_0102_0304, ST_BEAM_OK)
    assert frame[0] == 0xA5 and frame[1] == 0x12
    assert frame[2:8] == bytes([0x04, 0x03, 0x02, 0x01, 0x00, 0x00])   # int48 little-endian
    assert frame[8] == ST_BEAM_OK
    assert frame[9] == crc8(frame, 1, 9)
    neg = encode_position(0, -2, ST_BEAM_OK)
    assert neg[2:8] == b"\xfe\xff\xff\xff\xff\xff"
    assert decode_count(neg) == (0, -2, ST_BEAM_OK, True)


frames_st = st.lists(st.tuples(st.integers(0, 255), st.integers(-(1 << 47), (1 << 47) - 1), st.integers(0, 15)),
                     min_size=1, max_size=12)
garbage_st = st.binary(max_size=25).map(lambda b: bytes(x for x in b if x != 0xA5))


@settings(max_examples=150, deadline=None)
@given(frames=frames_st, garbage=st.lists(garbage_st, min_size=13, max_size=13), cut=st.integers(1, 17))
def test_parser_recovers_every_frame_through_garbage_and_any_chunking(frames, garbage, cut):
    stream = b"".join(garbage[k] + encode_position(*fr) for k, fr in enumerate(frames)) + garbage[-1]
    p = FrameParser()
    out = []
    for k in range(0, len(stream), cut):
        p.feed(stream[k:k + cut])
        while p.next_frame():
            assert p.crc_ok
            out.append((p.seq, p.count, p.status))
    assert out == frames


def test_parser_reports_bad_crc_then_resyncs_on_next_sync():
    bad = bytearray(encode_position(1, 1000, ST_BEAM_OK))
    bad[9] ^= 0xFF
    p = FrameParser()
    p.feed(bytes(bad) + b"\xa5\x00" + encode_position(2, 2000, ST_BEAM_OK))
    results = []
    while p.next_frame():
        results.append((p.crc_ok, p.count if p.crc_ok else None))
    assert results[0] == (False, None)
    assert results[-1] == (True, 2000)
    assert all(not ok for ok, _ in results[:-1])


# -- scripted board on a pty --------------------------------------------------------------
class ScriptedBoard(threading.Thread):
    """Answers 'I' and 'S'; answers each 'P' with the next script item:
    ("good", count) ("garbage", count) ("garbage_sync", count) ("badcrc", count)
    ("skip", count) ("beam", count) ("glitch", count) ("silence",) ("late", count, delay_s)."""

    def __init__(self, script=(), identity="TEST board 1"):
        super().__init__(daemon=True)
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self.script = list(script)
        self.identity = identity
        self.seq = 0
        self.status_count = 0
        self.stop_flag = False
        self.triggers = 0

    def frame(self, count, status=ST_BEAM_OK):
        fr = encode_position(self.seq, count, status)
        self.seq = (self.seq + 1) & 0xFF
        return fr

    def run(self):
        while not self.stop_flag:
            r, _, _ = select.select([self.master], [], [], 0.05)
            if not r:
                continue
            try:
                data = os.read(self.master, 256)
            except OSError:
                return
            for b in data:
                if b == 0x49 and self.identity is not None:
                    os.write(self.master, self.identity.encode() + b"\n")
                elif b == 0x53:
                    os.write(self.master, self.frame(self.status_count))
                elif b == 0x50:
                    self.triggers += 1
                    self.answer(self.script.pop(0) if self.script else ("silence",))

    def answer(self, item):
        kind = item[0]
        if kind == "silence":
            return
        count = item[1]
        if kind == "good":
            out = self.frame(count)
        elif kind == "garbage":
            out = b"\x00\x13\x7f\xff" + self.frame(count)
        elif kind == "garbage_sync":
            out = b"\x01\xa5\x02\x03" + self.frame(count)
        elif kind == "badcrc":
            out = bytearray(self.frame(count))
            out[9] ^= 0x01
        elif kind == "skip":
            self.seq = (self.seq + 1) & 0xFF
            out = self.frame(count)
        elif kind == "beam":
            out = self.frame(count, status=0)
        elif kind == "glitch":
            out = self.frame(count, status=ST_BEAM_OK | ST_GLITCH)
        elif kind == "late":
            time.sleep(item[2])
            out = self.frame(count)
        else:
            raise AssertionError(kind)
        os.write(self.master, bytes(out))

    def close(self):
        self.stop_flag = True
        self.join(timeout=2)
        os.close(self.master)
        os.close(self.slave)


@pytest.fixture
def board_factory():
    made = []

    def make(script=(), **kw):
        b = ScriptedBoard(script, **kw)
        b.start()
        made.append(b)
        return b

    yield make
    for b in made:
        b.close()


def open_driver(board, period_s=1.0, **kw):
    cfg = InterferometerConfig(port=board.path, frame_timeout_s=kw.pop("frame_timeout_s", 0.1),
                               startup_timeout_s=1.0, **kw)
    ifm = Interferometer(cfg)
    ifm.open(period_s)
    return ifm


def test_good_frames_give_count_times_scale(board_factory):
    board = board_factory([("good", 1000), ("good", -123_456_789_012), ("good", 0)])
    ifm = open_driver(board)
    try:
        assert ifm.identify() == "TEST board 1"
        assert ifm.sample() == FAULT_NONE
        assert ifm.position_m == pytest.approx(1000 * M_PER_COUNT, rel=1e-12)   # 1.2363 um
        assert ifm.sample() == FAULT_NONE
        assert ifm.position_m == pytest.approx(-123_456_789_012 * M_PER_COUNT, rel=1e-12)  # -152.6 m: int48 sign
        assert ifm.sample() == FAULT_NONE
        assert ifm.position_m == 0.0
        assert ifm.bad_frames == 0
    finally:
        ifm.close()


def test_scale_from_config_and_inversion(board_factory):
    board = board_factory([("good", 1000)])
    ifm = open_driver(board, n_air=1.000271, electronics=256.0, fold=2.0, invert=True)
    try:
        assert ifm.sample() == FAULT_NONE
        assert ifm.position_m == pytest.approx(-1000 * 632.9914e-9 / (1.000271 * 512.0), rel=1e-12)
    finally:
        ifm.close()


@pytest.mark.parametrize("kind", ["garbage", "garbage_sync"])
def test_garbage_before_a_frame_is_skipped(board_factory, kind):
    board = board_factory([("good", 5), (kind, 77), ("good", 78)])
    ifm = open_driver(board)
    try:
        assert [ifm.sample() for _ in range(3)] == [FAULT_NONE] * 3
        assert ifm.position_m == pytest.approx(78 * M_PER_COUNT)
    finally:
        ifm.close()


@pytest.mark.parametrize("kind, detail", [("badcrc", "crc"), ("skip", "sequence"), ("glitch", "glitch"),
                                          ("silence", "timeout")])
def test_bad_frame_is_a_sensor_fault_and_keeps_the_last_good_position(board_factory, kind, detail):
    board = board_factory([("good", 400), (kind, 999_999)])
    ifm = open_driver(board)
    try:
        assert ifm.sample() == FAULT_NONE
        assert ifm.sample() == FAULT_SENSOR
        assert detail in ifm.detail and "bad_frame_tolerance = 0: none tolerated" in ifm.detail
        assert ifm.position_m == pytest.approx(400 * M_PER_COUNT)   # never the bad frame's value
    finally:
        ifm.close()


def test_beam_loss_is_never_tolerated(board_factory):
    board = board_factory([("good", 10), ("beam", 50_000)])
    ifm = open_driver(board, bad_frame_tolerance=5)
    try:
        assert ifm.sample() == FAULT_NONE
        assert ifm.sample() == FAULT_BEAM
        assert ifm.position_m == pytest.approx(10 * M_PER_COUNT)
    finally:
        ifm.close()


def test_tolerance_of_one_bad_frame_but_not_two_in_a_row(board_factory):
    board = board_factory([("good", 1), ("badcrc", 2), ("good", 3), ("badcrc", 4), ("silence",)])
    ifm = open_driver(board, bad_frame_tolerance=1)
    try:
        assert ifm.sample() == FAULT_NONE and not ifm.stale
        assert ifm.sample() == FAULT_NONE          # tolerated ...
        assert ifm.position_m == pytest.approx(1 * M_PER_COUNT)   # ... with the last good position
        assert ifm.stale                           # ... marked as not a measurement
        assert ifm.sample() == FAULT_NONE and not ifm.stale
        assert ifm.position_m == pytest.approx(3 * M_PER_COUNT)
        assert ifm.sample() == FAULT_NONE and ifm.stale   # one bad again: tolerated
        assert ifm.sample() == FAULT_SENSOR        # second in a row: fault
        assert ifm.bad_frames == 3
        # the fault names what happened, how many, and the config key that allowed them
        assert ifm.detail == ("interferometer: no frame within the timeout (the last of 2 bad frames in a row; "
                              "[hw.interferometer] bad_frame_tolerance = 1)")
    finally:
        ifm.close()


def test_late_answer_is_discarded_not_taken_for_the_next_sample(board_factory):
    # the answer to trigger 2 comes after its timeout; trigger 3 must return count 3,
    # not the stale count 2 that arrives first
    board = board_factory([("good", 1), ("late", 2, 0.15), ("good", 3), ("good", 4)])
    ifm = open_driver(board, bad_frame_tolerance=1, frame_timeout_s=0.1)
    try:
        assert ifm.sample() == FAULT_NONE
        assert ifm.sample() == FAULT_NONE and "timeout" in ifm.detail
        assert ifm.position_m == pytest.approx(1 * M_PER_COUNT)
        assert ifm.sample() == FAULT_NONE
        assert ifm.position_m == pytest.approx(3 * M_PER_COUNT)
        assert ifm.late_frames == 1
        assert ifm.sample() == FAULT_NONE
        assert ifm.position_m == pytest.approx(4 * M_PER_COUNT)
    finally:
        ifm.close()


def test_slow_baud_rate_is_refused_with_a_clear_message(board_factory):
    board = board_factory()
    cfg = InterferometerConfig(port=board.path, baudrate=115_200, frame_timeout_s=100e-6)
    with pytest.raises(HalError) as exc:
        Interferometer(cfg).open(400e-6)
    msg = str(exc.value)
    assert "115200" in msg and board.path in msg and "1100001" in msg   # 110 bits / (0.25 * 400 us) = 1.1 Mbaud


def test_silent_board_fails_identify_naming_the_port(board_factory):
    board = board_factory(identity=None)
    ifm = open_driver(board)
    try:
        with pytest.raises(HalError) as exc:
            ifm.identify()
        assert board.path in str(exc.value) and "identify" in str(exc.value)
    finally:
        ifm.close()


def test_missing_port_names_it():
    with pytest.raises(HalError) as exc:
        Interferometer(InterferometerConfig(port="/dev/nctf-no-such-port")).open(400e-6)
    assert "/dev/nctf-no-such-port" in str(exc.value) and "check [hw.interferometer] port" in str(exc.value)


def test_a_dangling_link_asks_whether_the_emulator_runs(tmp_path):
    link = tmp_path / "pty"
    link.symlink_to(tmp_path / "gone")                 # what a SIGKILLed nctf emulate leaves
    with pytest.raises(HalError, match="a dangling link: is nctf emulate running"):
        Interferometer(InterferometerConfig(port=str(link))).open(400e-6)


def test_status_request_reads_count_and_beam(board_factory):
    board = board_factory()
    board.status_count = -42
    ifm = open_driver(board)
    try:
        ifm.check_status()
        assert ifm.position_m == pytest.approx(-42 * M_PER_COUNT)
    finally:
        ifm.close()


def test_burst_of_late_answers_after_a_stall_never_leaves_the_driver_lagging(board_factory):
    # the board stalls 0.7 s on trigger 2, then answers 2, 3, 4, 5 at once: trigger 5
    # must get count 5 (by sequence number), not the oldest queued frame
    board = board_factory([("good", 1), ("late", 2, 0.7), ("good", 3), ("good", 4), ("good", 5), ("good", 6)])
    ifm = open_driver(board, bad_frame_tolerance=3, frame_timeout_s=0.2)
    try:
        assert ifm.sample() == FAULT_NONE
        assert [ifm.sample() for _ in range(3)] == [FAULT_NONE] * 3     # three tolerated timeouts
        assert ifm.position_m == pytest.approx(1 * M_PER_COUNT)
        assert ifm.sample() == FAULT_NONE
        assert ifm.position_m == pytest.approx(5 * M_PER_COUNT)
        assert ifm.late_frames == 3
        assert ifm.sample() == FAULT_NONE
        assert ifm.position_m == pytest.approx(6 * M_PER_COUNT)
    finally:
        ifm.close()


def test_deployment_hw_tables_parse_strictly():
    from pathlib import Path

    from drivers.axis import make_hw_axis
    from hal.config import read_toml

    root = Path(__file__).resolve().parents[1]
    for name in ("hw-emulated.toml", "hw-stage-pc.toml"):
        axis = make_hw_axis(read_toml(root / "config" / name)["hw"], where=name)
        assert axis.interferometer.m_per_count == pytest.approx(M_PER_COUNT, rel=1e-12)
        budget = axis.cfg.interferometer.frame_timeout_s + axis.cfg.amplifier.tpdo_deadline_s
        assert budget < 400e-6


def test_the_tick_never_selects_on_the_tty(board_factory, monkeypatch):
    """Linux's n_tty_poll waits, uninterruptibly and past select()'s timeout, for the
    kernel worker that moves received bytes into the line discipline: a SCHED_FIFO loop
    that select()s its serial port waits on an ordinary kworker (measured: up to 6.5 ms,
    each an overrun). With tty_wait = "fionread" the tick asks FIONREAD instead; only
    set-up select()s."""
    import drivers.interferometer as mod
    board = board_factory([("good", 7), ("garbage", 8), ("good", 9)])
    ifm = open_driver(board, frame_timeout_s=0.05, tty_wait="fionread")
    try:
        ifm.identify()
        seen = []
        real = mod.select.select

        def spy(r, w, x, *t):
            seen.append(list(r))
            return real(r, w, x, *t)

        monkeypatch.setattr(mod.select, "select", spy)
        assert ifm.sample() == FAULT_NONE and ifm.count == 7
        assert ifm.sample() == FAULT_NONE and ifm.count == 8
        assert ifm.sample() == FAULT_NONE and ifm.count == 9
        assert all(ifm._fd not in r for r in seen), seen
    finally:
        ifm.close()


def test_a_reset_connection_says_the_link_closed():
    """A socket:// link whose server was killed reads ECONNRESET (a review saw "serial I/O
    error" where docs/deploy.md says "the link closed"); any other OSError stays an I/O error."""
    import errno
    from drivers.interferometer import D_IO, D_RESET
    ifm = Interferometer(InterferometerConfig(port="socket://127.0.0.1:1"))
    for code, detail in ((errno.ECONNRESET, D_RESET), (errno.EPIPE, D_RESET), (errno.EIO, D_IO)):
        ifm._io_error(OSError(code, "x"))
        assert ifm.detail is detail and ifm._code == FAULT_SENSOR
    assert "the link closed" in D_RESET
