"""The socketcand raw-mode wire format (ASCII over TCP) for the amplifier's tick, without
python-can in the hot path: RPDO1 + SYNC encoded into one preallocated line, received
frames parsed from a preallocated buffer into a preallocated data buffer.

Why: python-can's `SocketCanDaemonBus.recv(0)` costs a select(), a str decode, string
splitting, a `can.Message` and a deque per frame, and its `send()` formats a new string
per frame; that is most of the driver's own CPU per tick (docs/benchmarks.md). The
format is exactly the one python-can speaks (can/interfaces/socketcand/socketcand.py) and
socketcand documents:
  client -> server  `< send ID DLC B0 B1 .. >`      (ID hex, 3 digits = 11-bit id)
  server -> client  `< frame ID SECS.USECS DATA >`  (DATA hex; spaces between bytes accepted)
Bytes are written as two hex digits ("0F"); socketcand and python-can read them with
%x / int(x, 16), so "0F" and python-can's "f" are the same byte (tests/test_socketcand_raw.py
checks every encoding and parse against python-can's own functions).

The connection set-up (`< hi >`, `< open >`, `< rawmode >`) stays python-can's: this class
only takes over the socket of an open python-can bus, for the loop.
"""

from __future__ import annotations

import array
import errno
import fcntl
import socket
import termios
from typing import Callable

#: "00".."FF" as bytes, indexed by the byte value
HEX2 = tuple(f"{v:02X}".encode("ascii") for v in range(256))
#: ASCII code -> hex digit value, -1 if not a hex digit
_HEXVAL = tuple(int(chr(c), 16) if chr(c) in "0123456789abcdefABCDEF" else -1 for c in range(256))
_LT = 0x3C      # '<'
_GT = 0x3E      # '>'
_SP = 0x20
_FRAME = b"< frame "

RX_CAPACITY = 8192


def send_line_layout(cob_id: int, dlc: int) -> tuple[bytes, tuple[int, ...]]:
    """The line `< send ID DLC 00 .. 00 >` for an 11-bit id and the offsets of each data
    byte's two hex digits in it."""
    head = f"< send {cob_id & 0x7FF:03X} {dlc:X} ".encode("ascii")
    offsets = tuple(len(head) + 3 * j for j in range(dlc))
    return head + b"00 " * dlc + b">", offsets


class SocketcandRaw:
    """The loop's side of an open socketcand connection. `send_cycle(payload)` sends the
    RPDO1 line (payload = the packed RPDO1 bytes) and the SYNC line in one write;
    `pump(handler)` reads what has arrived (no wait) and calls
    `handler(cob_id, data)` per frame, data a memoryview of its bytes (valid only during
    the call). Transport errors are OSError; a closed connection (EOF) is `lost`."""

    def __init__(self, sock: socket.socket, rpdo_cob: int, rpdo_len: int, sync_cob: int,
                 extra_cob: int = -1, extra_payload: bytes = b"") -> None:
        self.sock = sock
        self.fd = sock.fileno()
        rline, self._offsets = send_line_layout(rpdo_cob, rpdo_len)
        sline, _ = send_line_layout(sync_cob, 0)
        self._tx = bytearray(rline + sline)
        self._tx_view = memoryview(self._tx)
        if extra_cob >= 0:   # a constant frame sent now and then (the master heartbeat)
            line, offs = send_line_layout(extra_cob, len(extra_payload))
            buf = bytearray(line)
            for j, off in enumerate(offs):
                buf[off:off + 2] = HEX2[extra_payload[j]]
            self._extra = bytes(buf)
        else:
            self._extra = b""
        self.payload = bytearray(rpdo_len)          # the caller packs RPDO1 here
        self._rx = bytearray(RX_CAPACITY)
        self._rx_view = memoryview(self._rx)
        self._rx_len = 0
        self._data = bytearray(8)
        self._data_views = tuple(memoryview(self._data)[:n] for n in range(9))
        self._inq = array.array("i", [0])
        self.lost = False
        self.stalled = False     # lost because the server stopped reading (not EOF)
        self.bad_lines = 0

    # -- transmit ---------------------------------------------------------------------
    def send_cycle(self) -> None:
        """RPDO1 (from `payload`) + SYNC in one write."""
        tx = self._tx
        p = self.payload
        for j, off in enumerate(self._offsets):
            tx[off:off + 2] = HEX2[p[j]]
        self._send(self._tx_view)

    def send_extra(self) -> None:
        self._send(self._extra)

    def _send(self, data) -> None:
        """Never blocks: a server that stopped reading fills the socket's buffer (~a few
        seconds of frames), and a blocking send would then hold the loop forever. A send
        that does not go out whole leaves a partial line in the stream, so the
        connection is lost from then on (`lost`, `stalled`) and OSError is raised."""
        try:
            n = self.sock.send(data, socket.MSG_DONTWAIT)
        except BlockingIOError:
            n = 0
        if n != len(data):
            self.lost = self.stalled = True
            raise BlockingIOError(errno.EAGAIN, "socketcand server not reading (send buffer full)")

    # -- receive ------------------------------------------------------------------------
    def pump(self, handler: Callable[[int, memoryview], None]) -> None:
        """Read what is waiting (FIONREAD first: no exception when nothing is there) and
        hand each complete frame to `handler`."""
        fcntl.ioctl(self.fd, termios.FIONREAD, self._inq, True)
        n = self._inq[0]
        if n <= 0:
            # nothing waiting, or end of file (the server closed the connection): FIONREAD
            # cannot tell; a non-blocking recv can (rare in the loop: the TPDO1 of the
            # previous SYNC is normally waiting)
            self.check_eof()
            return
        if self._rx_len + n > RX_CAPACITY:
            n = RX_CAPACITY - self._rx_len
            if n <= 0:                      # a line longer than the buffer: not socketcand
                self._rx_len = 0
                self.bad_lines += 1
                n = RX_CAPACITY
        got = self.sock.recv_into(self._rx_view[self._rx_len:], n)
        if got == 0:
            self.lost = True
            return
        self._rx_len += got
        self._parse(handler)

    def check_eof(self) -> bool:
        """FIONREAD said 0 bytes: a zero-length non-blocking recv is EOF. Sets and returns
        `lost` (a byte that arrived in between is kept)."""
        if self._rx_len >= RX_CAPACITY:
            return self.lost
        try:
            got = self.sock.recv_into(self._rx_view[self._rx_len:], 1, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return self.lost
        if got == 0:
            self.lost = True
        else:
            self._rx_len += got
        return self.lost

    def _parse(self, handler: Callable[[int, memoryview], None]) -> None:
        rx = self._rx
        end = self._rx_len
        pos = 0
        hv = _HEXVAL
        while True:
            start = rx.find(_LT, pos, end)
            if start < 0:
                pos = end
                break
            stop = rx.find(_GT, start, end)
            if stop < 0:
                pos = start            # incomplete: keep it for the next read
                break
            pos = stop + 1
            if not rx.startswith(_FRAME, start, stop):
                continue               # `< ok >`, `< echo >`, `< error .. >`: not data frames
            # ID
            i = start + 8
            cob = 0
            c = hv[rx[i]]
            while c >= 0:
                cob = (cob << 4) | c
                i += 1
                c = hv[rx[i]]
            if rx[i] != _SP or i == start + 8:
                self.bad_lines += 1
                continue
            # timestamp: skip to the next space
            i = rx.find(_SP, i + 1, stop)
            if i < 0:
                self.bad_lines += 1
                continue
            # data: hex digit pairs up to '>', spaces between bytes allowed
            data = self._data
            n = 0
            hi = -1
            ok = True
            for k in range(i + 1, stop):
                c = hv[rx[k]]
                if c < 0:
                    if rx[k] == _SP and hi < 0:
                        continue
                    ok = False
                    break
                if hi < 0:
                    hi = c
                else:
                    if n == 8:
                        ok = False
                        break
                    data[n] = (hi << 4) | c
                    n += 1
                    hi = -1
            if not ok or hi >= 0:
                self.bad_lines += 1
                continue
            handler(cob, self._data_views[n])
        # keep the unparsed rest at the front
        rest = end - pos
        if rest > 0 and pos > 0:
            self._rx_view[0:rest] = self._rx_view[pos:end]
        self._rx_len = rest
