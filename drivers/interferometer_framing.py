"""Framing of the laser-interferometer axis readout (docs/devices.md): bytes <-> values, no
transport. The position is x = count * lambda_vac / (n_air * electronics * fold), the
1.24 nm sensor of the paper (section 4, the plant output y of eq. 1).

Position frame, 10 bytes:  0xA5 | seq u8 | count int48 LE | status u8 | crc8
crc8 over bytes 1..8, polynomial 0x07, init 0x00, no reflection, no final xor.
"""

from __future__ import annotations

import struct

SYNC = 0xA5
FRAME_LEN = 10

REQ_POSITION = b"P"   # 0x50: latch the count and answer one position frame
REQ_IDENTIFY = b"I"   # 0x49: answer one ASCII line ending in b"\n"
REQ_ZERO = b"Z"       # 0x5A: zero the count; no answer
REQ_STATUS = b"S"     # 0x53: answer one frame (same format) without a trigger latch

# status bits
ST_BEAM_OK = 0x01     # beam / signal OK (a *cleared* bit is a beam loss)
ST_GLITCH = 0x02      # velocity or signal error since the last frame
ST_OVERFLOW = 0x04    # count overflow
ST_NO_REF = 0x08      # reference not set

INT48_MIN = -(1 << 47)
INT48_MAX = (1 << 47) - 1

#: sync, seq, count low u32, count high int16, status, crc  (little-endian, no padding)
FRAME_STRUCT = struct.Struct("<BBIhBB")


def _make_crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


CRC8_TABLE = _make_crc_table()


def crc8(data, start: int = 0, end: int | None = None) -> int:
    """CRC-8 (poly 0x07, init 0) over data[start:end] without slicing."""
    t = CRC8_TABLE
    crc = 0
    if end is None:
        end = len(data)
    for k in range(start, end):
        crc = t[crc ^ data[k]]
    return crc


def encode_position(seq: int, count: int, status: int) -> bytes:
    """One position frame (for emulators and tests)."""
    if not INT48_MIN <= count <= INT48_MAX:
        raise ValueError(f"count {count} does not fit int48")
    buf = bytearray(FRAME_LEN)
    pack_position_into(buf, 0, seq, count, status)
    return bytes(buf)


def pack_position_into(buf: bytearray, offset: int, seq: int, count: int, status: int) -> None:
    """Write one position frame into `buf` at `offset` (no allocation)."""
    lo = count & 0xFFFFFFFF
    hi = (count >> 32) & 0xFFFF
    if hi >= 0x8000:
        hi -= 0x10000
    FRAME_STRUCT.pack_into(buf, offset, SYNC, seq & 0xFF, lo, hi, status & 0xFF, 0)
    buf[offset + 9] = crc8(buf, offset + 1, offset + 9)


def decode_count(buf, offset: int = 0) -> tuple[int, int, int, bool]:
    """(seq, count, status, crc_ok) of the frame at buf[offset]; buf[offset] must be SYNC."""
    _, seq, lo, hi, status, crc = FRAME_STRUCT.unpack_from(buf, offset)
    return seq, (hi << 32) | lo, status, crc == crc8(buf, offset + 1, offset + 9)


class FrameParser:
    """Streaming parser over a preallocated buffer: feed bytes, take frames.

    Bytes before a 0xA5 are garbage and skipped; a frame whose crc fails is reported
    (`crc_ok` False) and the parser resynchronises on the next 0xA5 after its first
    byte, so a 0xA5 inside a corrupt frame cannot hide the next good one.

    Usage in the hot path: `n = os.readv(fd, [parser.tail()])`, `parser.commit(n)`, then
    `while parser.next_frame(): use parser.seq, parser.count, parser.status, parser.crc_ok`.
    """

    SIZE = 256

    def __init__(self) -> None:
        self.buf = bytearray(self.SIZE)
        self._mv = memoryview(self.buf)
        # one preallocated writable tail view per fill level: tail() allocates nothing
        self._tails = [self._mv[k:] for k in range(self.SIZE)]
        self.start = 0
        self.end = 0
        self.garbage_bytes = 0   # bytes skipped while hunting for SYNC (diagnostics)
        self.seq = 0
        self.count = 0
        self.status = 0
        self.crc_ok = True

    def reset(self) -> None:
        self.start = self.end = 0

    def tail(self) -> memoryview:
        """Writable view of the free space (compacts first when needed)."""
        if self.end >= self.SIZE - FRAME_LEN:
            self._compact()
        return self._tails[self.end]

    def free(self) -> int:
        return self.SIZE - self.end

    def commit(self, n: int) -> None:
        self.end += n

    def feed(self, data: bytes) -> None:
        """Copy `data` in (tests, emulators; not the hot path)."""
        for k in range(0, len(data), 64):
            chunk = data[k:k + 64]
            view = self.tail()
            view[: len(chunk)] = chunk
            self.commit(len(chunk))

    def _compact(self) -> None:
        n = self.end - self.start
        if self.start:
            self.buf[0:n] = self.buf[self.start:self.end]
        self.start, self.end = 0, n
        if self.end >= self.SIZE - FRAME_LEN:
            # a full buffer of garbage: keep only the last bytes that could start a frame
            self.garbage_bytes += self.end - FRAME_LEN
            self.buf[0:FRAME_LEN] = self.buf[self.end - FRAME_LEN:self.end]
            self.end = FRAME_LEN

    def next_frame(self) -> bool:
        """Parse the next complete frame; True when `seq/count/status/crc_ok` are set."""
        buf = self.buf
        s, e = self.start, self.end
        while s < e and buf[s] != SYNC:
            s += 1
        self.garbage_bytes += s - self.start
        if e - s < FRAME_LEN:
            if s == e:
                s = e = 0
            self.start, self.end = s, e
            return False
        seq, count, status, ok = decode_count(buf, s)
        self.seq, self.count, self.status, self.crc_ok = seq, count, status, ok
        s = s + FRAME_LEN if ok else s + 1
        if s == e:
            s = e = 0
        self.start, self.end = s, e
        return True

    def pending(self) -> int:
        return self.end - self.start


class CountScale:
    """count -> metres: lambda_vac / (n_air * electronics * fold)."""

    def __init__(self, wavelength_vac_m: float, n_air: float, electronics: float, fold: float, invert: bool = False) -> None:
        self.m_per_count = wavelength_vac_m / (n_air * electronics * fold)
        if invert:
            self.m_per_count = -self.m_per_count

    def to_m(self, count: int) -> float:
        return count * self.m_per_count
