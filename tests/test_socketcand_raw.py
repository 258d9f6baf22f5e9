"""The amplifier's raw socketcand path (drivers/socketcand_raw.py) against python-can's
own socketcand functions (can/interfaces/socketcand/socketcand.py, not written here):
every `< send .. >` line it writes means the same frame as python-can's encoder's, every
`< frame .. >` line python-can parses is parsed to the same id and data, split anywhere
across reads; over a real socket pair, EOF is `lost`; and the loop's drain allocates
nothing that stays."""

from __future__ import annotations

import gc
import socket
import sys
import tracemalloc

import can
from can.interfaces.socketcand.socketcand import (
    convert_ascii_message_to_can_message, convert_can_message_to_ascii_message,
)
import pytest
from hypothesis import given, settings, strategies as st

from drivers.socketcand_raw import SocketcandRaw, send_line_layout
from sim_backend.socketcand_server import format_frame, parse_send

ids11 = st.integers(0, 0x7FF)
payloads = st.binary(min_size=0, max_size=8)


def send_tokens(line: bytes | str) -> tuple[int, int, list[int]]:
    """`< send ID DLC B0 .. >` -> (id, dlc, bytes) read as socketcand reads it (%x)."""
    text = line.decode("ascii") if isinstance(line, bytes) else line
    assert text.startswith("< send ") and text.endswith(" >"), text
    parts = text[7:-2].split()
    return int(parts[0], 16), int(parts[1], 16), [int(x, 16) for x in parts[2:]]


def pair(rpdo_cob=0x201, rpdo_len=6, hb=(-1, b"")):
    a, b = socket.socketpair()
    return SocketcandRaw(a, rpdo_cob, rpdo_len, 0x080, hb[0], hb[1]), b


@settings(max_examples=300, deadline=None)
@given(cob=ids11, data=payloads)
def test_send_line_means_what_python_cans_encoder_means(cob, data):
    raw, peer = pair(cob, len(data))
    try:
        raw.payload[:] = data
        raw.send_cycle()
        got = peer.recv(4096)
        rpdo_line, sync_line = got[:got.index(b">") + 1], got[got.index(b">") + 1:]
        theirs = convert_can_message_to_ascii_message(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
        assert send_tokens(rpdo_line) == send_tokens(theirs) == (cob, len(data), list(data))
        sync = convert_can_message_to_ascii_message(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        assert send_tokens(sync_line) == send_tokens(sync) == (0x80, 0, [])
        # and the emulator's server reads it (what `nctf emulate` runs)
        assert parse_send(rpdo_line.decode()[1:-1].strip()) == (cob, bytes(data))
    finally:
        raw.sock.close()
        peer.close()


def test_heartbeat_line():
    raw, peer = pair(hb=(0x77E, bytes((0x05,))))
    try:
        raw.send_extra()
        assert send_tokens(peer.recv(100)) == (0x77E, 1, [5])
    finally:
        raw.sock.close()
        peer.close()


def frame_line(cob: int, data: bytes, ts: float, spaced: bool, ext: bool) -> bytes:
    ident = f"{cob:08X}" if ext else f"{cob:03X}"
    hexdata = " ".join(f"{b:02X}" for b in data) if spaced else data.hex().upper()
    return f"< frame {ident} {ts:.6f} {hexdata} >".encode()


@settings(max_examples=200, deadline=None)
@given(frames=st.lists(st.tuples(ids11, payloads, st.floats(0, 2e9)), min_size=1, max_size=12),
       cuts=st.lists(st.integers(1, 40), max_size=30), noise=st.booleans())
def test_frames_parse_as_python_can_parses_them_split_anywhere(frames, cuts, noise):
    lines = [frame_line(c, d, t, False, False) for c, d, t in frames]
    expect = []
    for ln in lines:
        m = convert_ascii_message_to_can_message(ln.decode())
        expect.append((m.arbitration_id, bytes(m.data)))
    assert expect == [(c, d) for c, d, _ in frames]
    stream = b"".join((b"< ok >" if noise and k % 3 == 0 else b"") + ln for k, ln in enumerate(lines))
    raw, peer = pair()
    got = []
    try:
        pos = 0
        for cut in cuts + [len(stream)]:
            chunk = stream[pos:pos + cut]
            pos += len(chunk)
            if chunk:
                peer.sendall(chunk)
                raw.pump(lambda cob, data: got.append((cob, bytes(data))))
    finally:
        raw.sock.close()
        peer.close()
    assert got == expect
    assert raw.bad_lines == 0 and not raw.lost


def test_the_emulators_frames_and_spaced_data_and_extended_ids():
    raw, peer = pair()
    got = []
    try:
        peer.sendall(format_frame(0x181, b"\x37\x02\x40\x42\x0f\x00") + frame_line(0x1ABCDEF, b"\x01\xf1", 1.5, True, True)
                     + b"< frame 701 12.000001 >" + b"< error 0 1.0 >")
        raw.pump(lambda cob, data: got.append((cob, bytes(data))))
    finally:
        raw.sock.close()
        peer.close()
    assert got == [(0x181, b"\x37\x02\x40\x42\x0f\x00"), (0x1ABCDEF, b"\x01\xf1"), (0x701, b"")]


def test_garbled_lines_are_counted_not_delivered():
    raw, peer = pair()
    got = []
    try:
        peer.sendall(b"< frame 181 1.0 0Z >< frame 1.0 00 >< frame 181 1.0 123 >< frame 181 1.0 0011223344556677889 >")
        raw.pump(lambda cob, data: got.append((cob, bytes(data))))
    finally:
        raw.sock.close()
        peer.close()
    assert got == [] and raw.bad_lines == 4


def test_eof_is_lost_and_nothing_waiting_is_not():
    raw, peer = pair()
    try:
        raw.pump(lambda cob, data: None)
        assert not raw.lost
        peer.close()
        raw.pump(lambda cob, data: None)
        assert raw.lost
    finally:
        raw.sock.close()


def test_drain_allocates_nothing_that_stays():
    raw, peer = pair()
    line = format_frame(0x181, b"\x37\x02\x40\x42\x0f\x00")
    seen = [0]

    def handler(cob, data):
        seen[0] += 1

    try:
        for _ in range(500):                       # warm up
            peer.sendall(line)
            raw.payload[0] = 0x0F
            raw.send_cycle()
            peer.recv(4096)
            raw.pump(handler)
        gc.collect()
        gc.disable()
        blocks0 = sys.getallocatedblocks()
        tracemalloc.start()
        base, _ = tracemalloc.get_traced_memory()
        for _ in range(5000):
            peer.sendall(line)
            raw.send_cycle()
            peer.recv(4096)
            raw.pump(handler)
        current, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        blocks = sys.getallocatedblocks() - blocks0
    finally:
        gc.enable()
        raw.sock.close()
        peer.close()
    assert seen[0] == 5500
    assert current - base < 1024 and blocks < 64, (current - base, blocks)


def test_layout_offsets():
    line, offs = send_line_layout(0x201, 2)
    assert line == b"< send 201 2 00 00 >" and [line[o:o + 2] for o in offs] == [b"00", b"00"]


def test_a_server_that_stops_reading_is_a_lost_connection_never_a_blocking_send():
    """The peer never reads: the socket's buffer fills, and the send that does not go
    out whole raises at once (the loop would otherwise block in sendall forever) and
    marks the connection lost and stalled."""
    raw, peer = pair()
    try:
        raw.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
        sent = 0
        with pytest.raises(BlockingIOError):
            for _ in range(1_000_000):
                raw.send_cycle()
                sent += 1
        assert sent > 10                      # it sent while there was room
        assert raw.lost and raw.stalled
    finally:
        raw.sock.close()
        peer.close()
