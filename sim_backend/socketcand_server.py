"""A minimal socketcand-protocol server (raw mode only) so that another process can open
the emulated CAN bus with python-can's `socketcand` interface, on 127.0.0.1 only.

Protocol as python-can's can/interfaces/socketcand speaks it (ASCII, one message
between '<' and '>'):  server "< hi >"; client "< open CHANNEL >" -> "< ok >";
client "< rawmode >" -> "< ok >"; client "< send ID DLC B0 B1 .. >" (hex, no padding);
server "< frame ID SECS.USECS HEXDATA >" (ID 3 hex digits = standard 11-bit id).
No emulated-stage logic here: the emulator's selector loop calls these classes.
"""

from __future__ import annotations

import socket
import struct
import sys
import time
from typing import Callable

#: the kernel's receive time of each read (SO_TIMESTAMPNS; its cmsg has the same number)
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_STAMPS = sys.platform.startswith("linux")
_ANC_BYTES = socket.CMSG_SPACE(16) if _STAMPS else 0


def format_frame(cob_id: int, data: bytes, timestamp_s: float | None = None) -> bytes:
    t = time.time() if timestamp_s is None else timestamp_s
    ident = f"{cob_id & 0x7FF:03X}" if cob_id <= 0x7FF else f"{cob_id & 0x1FFFFFFF:08X}"
    return f"< frame {ident} {t:.6f} {bytes(data).hex().upper()} >".encode("ascii")


def parse_send(body: str) -> tuple[int, bytes] | None:
    """'send ID DLC B0 ..' (without the angle brackets) -> (id, data)."""
    parts = body.split()
    if len(parts) < 3 or parts[0] != "send":
        return None
    try:
        cob = int(parts[1], 16)
        dlc = int(parts[2], 16)
        data = bytes(int(x, 16) for x in parts[3:3 + dlc])
    except ValueError:
        return None
    if len(data) != dlc or dlc > 8:
        return None
    return cob, data


class SocketcandClient:
    """One TCP connection: handshake state, input buffer, output."""

    def __init__(self, sock: socket.socket, channel: str, on_frame: Callable[["SocketcandClient", int, bytes], None]) -> None:
        self.sock = sock
        self.channel = channel
        self.on_frame = on_frame
        self.raw = False
        self.opened = False
        self.closed = False
        self._buf = ""
        #: when the bytes of the last read reached this host (time.monotonic() seconds): the
        #: kernel's stamp of the last segment read, not the moment this process read it
        #: (it may have been descheduled for ms meanwhile); the read's own time without one
        self.rx_s = 0.0
        self._stamped = False
        if _STAMPS:
            try:
                sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self._stamped = True
            except OSError:
                pass
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(1.0)
        self._send(b"< hi >")

    def _send(self, data: bytes) -> None:
        try:
            self.sock.sendall(data)
        except OSError:
            # not closed here: the owner's selector still holds the descriptor, and a
            # new connection given the same number would clash with it (it killed the
            # emulator's loop); the owner drops `closed` clients (unregister, then close)
            self.closed = True

    #: after `< ok >` to rawmode, no frame for this long: python-can's socketcand client reads
    #: the ok with one recv() and refuses anything more in it ("Expected '< ok >' got:
    #: '< ok >< frame 701 ... >'"), which a drive's heartbeat right then would cause
    RAW_SETTLE_S = 0.02

    def send_frame(self, cob_id: int, data: bytes) -> None:
        if self.raw and not self.closed:
            self._send(format_frame(cob_id, data))

    def on_readable(self) -> None:
        anc: list = []
        try:
            if self._stamped:
                chunk, anc, _, _ = self.sock.recvmsg(4096, _ANC_BYTES)
            else:
                chunk = self.sock.recv(4096)
        except OSError:
            chunk = b""
        self.rx_s = time.monotonic()
        for level, kind, raw in anc:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(raw) >= 16:
                sec, ns = struct.unpack_from("qq", raw)
                self.rx_s = sec + ns * 1e-9 - (time.time() - time.monotonic())   # realtime -> monotonic
        if not chunk:
            self.closed = True          # EOF: the owner drops it
            return
        self._buf += chunk.decode("ascii", "replace")
        while True:
            start = self._buf.find("<")
            end = self._buf.find(">", start + 1)
            if start < 0 or end < 0:
                if start < 0:
                    self._buf = ""
                break
            body = self._buf[start + 1:end].strip()
            self._buf = self._buf[end + 1:]
            self._message(body)

    def _message(self, body: str) -> None:
        word = body.split(" ", 1)[0]
        if word == "open":
            want = body[4:].strip()
            if want == self.channel:
                self.opened = True
                self._send(b"< ok >")
            else:
                self._send(f"< error no such bus {want!r}; this emulator serves {self.channel!r} >".encode())
        elif word == "rawmode":
            if self.opened:
                self._send(b"< ok >")
                time.sleep(self.RAW_SETTLE_S)      # once per connection, before any frame
                self.raw = True
            else:
                self._send(b"< error open a bus first >")
        elif word == "send" and self.raw:
            parsed = parse_send(body)
            if parsed is not None:
                self.on_frame(self, parsed[0], parsed[1])
        elif word == "echo":
            self._send(b"< echo >")
        # other socketcand modes (bcm, isotp, control) are not served

    def close(self) -> None:
        """Close the socket (the owner calls this after unregistering it)."""
        self.closed = True
        try:
            self.sock.close()
        except OSError:
            pass
