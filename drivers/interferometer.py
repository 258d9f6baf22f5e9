"""Laser-interferometer axis readout over a serial line (pyserial): one trigger byte per
tick, one 10-byte position frame back (framing in drivers.interferometer_framing).
Supplies the measured position y = x of eq. 1 to the loop, in metres.

Hot path (`sample`, or `trigger`/`receive`/`finish` when HwAxis overlaps it with the
amplifier's exchange): one write of a constant byte, reads into a preallocated buffer,
no logging, no exceptions for device problems: a fault code and a constant detail.
"""

from __future__ import annotations

import array
import errno
import fcntl
import os
import select
import socket
import stat
import termios
import time

from drivers.config import InterferometerConfig
from hal.errors import FAULT_BEAM, FAULT_NONE, FAULT_SENSOR, HalError
from drivers.interferometer_framing import (
    FRAME_LEN, REQ_IDENTIFY, REQ_POSITION, REQ_STATUS, REQ_ZERO, ST_BEAM_OK, ST_GLITCH,
    ST_NO_REF, ST_OVERFLOW, CountScale, FrameParser,
)

# bits on the wire for one request byte + one frame, 8N1 = 10 bits per byte
WIRE_BITS_PER_SAMPLE = (1 + FRAME_LEN) * 10

# constant details (tick-safe: no formatting in the hot path)
D_TIMEOUT = "interferometer: no frame within the timeout"
D_CRC = "interferometer: bad crc"
D_SEQ = "interferometer: sequence number gap"
D_GLITCH = "interferometer: glitch (velocity or signal error)"
D_BEAM = "interferometer: beam / signal lost"
D_OVERFLOW = "interferometer: count overflow"
D_NO_REF = "interferometer: reference not set"
D_IO = "interferometer: serial I/O error"
D_CLOSED = "interferometer: port not open"
D_EOF = "interferometer: the link closed (end of file)"
D_RESET = "interferometer: the link closed (connection reset)"   # a socket:// link whose server died

_RESET_ERRNOS = (errno.ECONNRESET, errno.EPIPE, errno.ECONNABORTED)

_NO_ERR = 0
_E_TIMEOUT = 1
_E_CRC = 2
_E_SEQ = 3
_E_GLITCH = 4
_BAD_DETAIL = (None, D_TIMEOUT, D_CRC, D_SEQ, D_GLITCH)


def min_baudrate(period_s: float, share: float) -> int:
    return int(WIRE_BITS_PER_SAMPLE / (share * period_s)) + 1


class Interferometer:
    """One interferometer axis board on a serial port.

    `sample()` -> FAULT_NONE, FAULT_SENSOR or FAULT_BEAM; `position_m` is always the
    last *good* position, `detail` says what went wrong, `bad_frames` counts them.
    """

    def __init__(self, cfg: InterferometerConfig) -> None:
        self.cfg = cfg
        self.device = f"interferometer {cfg.port}"
        self.scale = CountScale(cfg.wavelength_vac_m, cfg.n_air, cfg.electronics, cfg.fold, cfg.invert)
        self.m_per_count = self.scale.m_per_count
        self._ser = None
        self._fd = -1
        self._parser = FrameParser()
        self._inq = array.array("i", [0])
        self._iov = [self._parser.tail()]
        self._rl: list[int] = []
        self._none: tuple = ()
        self._timeout_s = cfg.frame_timeout_s
        self.fionread = cfg.tty_wait == "fionread"   # how the tick waits (POLL_S says why)
        self._tolerance = cfg.bad_frame_tolerance
        # the fault's detail once the tolerance is used up: the count and the config key
        # named, formatted here so that the tick only picks one
        tol = cfg.bad_frame_tolerance
        why = (f"the last of {tol + 1} bad frames in a row; [hw.interferometer] bad_frame_tolerance = {tol}"
               if tol else "[hw.interferometer] bad_frame_tolerance = 0: none tolerated")
        self._over_detail = tuple(None if d is None else f"{d} ({why})" for d in _BAD_DETAIL)
        self._expected = -1      # seq of the next trigger's answer (-1: accept any, after a resync)
        self._consecutive_bad = 0
        self._this_seq = -1
        self._err = _NO_ERR
        self._code = -1
        self.done = True
        self.deadline = 0.0
        self.position_m = 0.0
        self.stale = False       # the last finish() tolerated a bad frame: position_m is the last good one
        self.count = 0
        self.status = 0
        self.detail = ""
        self.bad_frames = 0
        self.late_frames = 0
        self.identity = ""
        self._period_s = 0.0

    # -- set-up (not tick-safe) ----------------------------------------------------
    def open(self, period_s: float) -> None:
        cfg = self.cfg
        wire_s = WIRE_BITS_PER_SAMPLE / cfg.baudrate
        if wire_s > cfg.max_period_share * period_s:
            raise HalError(
                f"baud rate {cfg.baudrate}: one request + frame takes {wire_s * 1e6:.0f} us on the wire, "
                f"more than max_period_share = {cfg.max_period_share:g} of the {period_s * 1e6:.0f} us period; "
                f"use at least {min_baudrate(period_s, cfg.max_period_share)} baud (default 3000000)",
                code="config", device=self.device)
        if cfg.frame_timeout_s >= period_s:
            raise HalError(
                f"frame_timeout_s = {cfg.frame_timeout_s * 1e6:.0f} us is not under the {period_s * 1e6:.0f} us period",
                code="config", device=self.device)
        import serial  # pyserial; imported here so framing users do not need it

        try:
            ser = serial.serial_for_url(cfg.port, baudrate=cfg.baudrate, bytesize=8, parity="N",
                                        stopbits=1, timeout=0, write_timeout=cfg.startup_timeout_s,
                                        exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            hint = ""
            if "://" not in cfg.port and not os.path.exists(cfg.port):
                hint = (" (no such device: check [hw.interferometer] port" + ("; a dangling link: is nctf emulate "
                        "running?" if os.path.islink(cfg.port) else "") + ")")
            elif "lock" in str(exc).lower():
                hint = " (another program has it open: `fuser` shows which)"
            raise HalError(f"cannot open the serial port at {cfg.baudrate} baud: {exc}{hint}",
                           device=self.device) from None
        try:
            fd = ser.fileno()
        except Exception:  # noqa: BLE001 - URL handlers without a descriptor
            ser.close()
            raise HalError("the port has no file descriptor (URL handlers like loop:// cannot serve the loop)",
                           device=self.device) from None
        if stat.S_ISSOCK(os.fstat(fd).st_mode):
            # socket:// (a serial device server's raw TCP mode, or the emulator's): the
            # one-byte trigger must leave at once, not wait for the last frame's ACK (Nagle)
            s = socket.socket(fileno=os.dup(fd))
            try:
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            finally:
                s.close()
        self._ser, self._fd = ser, fd
        self._rl = [fd]
        self._period_s = period_s
        self.resync()

    def close(self) -> None:
        ser, self._ser, self._fd = self._ser, None, -1
        if ser is not None:
            try:
                ser.close()
            except Exception:  # noqa: BLE001
                pass

    def resync(self) -> None:
        """Forget pending answers and the sequence number (after a fault, at start)."""
        if self._ser is not None:
            self._ser.reset_input_buffer()
        self._parser.reset()
        self._expected = -1
        self._consecutive_bad = 0

    def _read_until(self, deadline: float, want_line: bool) -> bytes:
        got = bytearray()
        while time.monotonic() < deadline:
            r, _, _ = select.select(self._rl, (), (), max(0.0, deadline - time.monotonic()))
            if r:
                got += os.read(self._fd, 256)
                if want_line and b"\n" in got:
                    break
                if not want_line and len(got) >= FRAME_LEN and 0xA5 in got and len(got) - got.index(0xA5) >= FRAME_LEN:
                    break
        return bytes(got)

    def identify(self) -> str:
        self._require_open()
        self.resync()
        os.write(self._fd, REQ_IDENTIFY)
        got = self._read_until(time.monotonic() + self.cfg.startup_timeout_s, want_line=True)
        if b"\n" not in got:
            raise HalError(
                f"no answer to the identify request 'I' within {self.cfg.startup_timeout_s:g} s "
                f"(got {len(got)} bytes: {got[:40].hex(' ') or 'nothing'}); check the port, cabling and baud rate",
                device=self.device)
        line = got.split(b"\n", 1)[0].decode("ascii", "replace").strip()
        if self.cfg.identity_prefix and not line.startswith(self.cfg.identity_prefix):
            raise HalError(f"identify answered {line!r}, expected it to start with {self.cfg.identity_prefix!r}",
                           device=self.device)
        self.identity = line
        self.resync()
        return line

    def zero(self) -> None:
        self._require_open()
        os.write(self._fd, REQ_ZERO)

    def read_status(self) -> tuple[int, int]:
        """Status request 'S' -> (count, status); raises HalError naming what came back."""
        self._require_open()
        self.resync()
        os.write(self._fd, REQ_STATUS)
        got = self._read_until(time.monotonic() + self.cfg.startup_timeout_s, want_line=False)
        p = self._parser
        p.feed(got)
        while p.next_frame():
            if p.crc_ok:
                self._expected = (p.seq + 1) & 0xFF
                self.count, self.status = p.count, p.status
                p.reset()
                return p.count, p.status
        raise HalError(
            f"no valid status frame within {self.cfg.startup_timeout_s:g} s "
            f"(got {len(got)} bytes: {got[:40].hex(' ') or 'nothing'})", device=self.device)

    def check_status(self) -> None:
        count, status = self.read_status()
        problems = []
        if not status & ST_BEAM_OK:
            problems.append("beam / signal lost")
        if status & ST_OVERFLOW:
            problems.append("count overflow")
        if status & ST_NO_REF and self.cfg.require_reference:
            problems.append("reference not set")
        if problems:
            raise HalError(f"status 0x{status:02X}: {', '.join(problems)} (count {count})", code="sensor",
                           device=self.device)
        self.position_m = count * self.m_per_count

    #: reset waits for the line to be silent for this, plus two trigger spacings of the
    #: faulted loop (2 x (frame_timeout_s + period)), before its status request: the loop
    #: triggers in every state, so a slow board still has answers in flight
    QUIET_S = 5e-3

    def wait_quiet(self) -> None:
        """Read and drop what arrives until the line has been silent for QUIET_S +
        2 x (frame_timeout_s + period), at most startup_timeout_s: the answers to the loop's earlier triggers must not be taken
        for the answers to reset's own requests (a board that answers 0.3 s late has
        ~750 of them in flight; after a resync() the driver takes any sequence number,
        and it locked onto that delayed stream: a reset accepted, the loop closed on
        0.3 s old positions). Raises HalError if the line never goes quiet. The status
        request after it (read_status) resyncs."""
        self._require_open()
        quiet_s = self.QUIET_S + 2.0 * (self._timeout_s + self._period_s)
        start = last = time.monotonic()
        dropped = 0
        while True:
            now = time.monotonic()
            if now - last >= quiet_s:
                break
            if now - start > self.cfg.startup_timeout_s:
                raise HalError(
                    f"still receiving answers to earlier triggers after {self.cfg.startup_timeout_s:g} s "
                    f"({dropped} bytes): the board answers far later than frame_timeout_s = "
                    f"{self._timeout_s * 1e6:.0f} us", code="sensor", device=self.device)
            r, _, _ = select.select(self._rl, (), (), quiet_s - (now - last))
            if r:
                got = os.read(self._fd, 4096)
                if not got:
                    raise HalError("the link closed (end of file)", code="sensor", device=self.device)
                dropped += len(got)
                last = time.monotonic()

    def check_timing(self) -> None:
        """Sample as the loop does (one trigger, frame_timeout_s) until one good frame,
        at most bad_frame_tolerance + 1 times (3 at least): a board that answers the
        start-up requests (startup_timeout_s) but not within the loop's timeout is
        refused here, at configure or reset, and not faulted on the first tick. Call it
        right after check_status(): its status frame gives the sequence number the first
        trigger's answer must carry, so an answer to an earlier trigger is not taken for
        it (after a resync() the first frame of any number is accepted)."""
        tries = max(self._tolerance + 1, 3)
        late0 = self.late_frames
        for _ in range(tries):
            code = self.sample()
            if code == FAULT_NONE and not self.stale:
                self.resync()
                return
            if code == FAULT_BEAM:
                break
        late = self.late_frames - late0
        detail = (f"{late} answers came after their trigger's timeout" if late else self.detail)
        self.resync()
        raise HalError(
            f"answers its start-up requests, but no good position frame within frame_timeout_s = "
            f"{self._timeout_s * 1e6:.0f} us in {tries} triggers ({detail}); the loop would fault on its "
            f"first tick: check the baud rate and the board's answer delay", code="sensor", device=self.device)

    def _require_open(self) -> None:
        if self._ser is None:
            raise HalError("port not open", device=self.device)

    # -- hot path --------------------------------------------------------------------
    # sample() = trigger() + poll() until done or the deadline + finish(). HwAxis calls
    # the parts itself to overlap this round trip with the amplifier's.
    #
    # tty_wait = "select" (the default): select() on the port until the deadline. For a
    # tty, Linux's n_tty_poll (and a read that finds nothing) first waits,
    # uninterruptibly and past any timeout, for the kernel worker that moves received
    # bytes into the line discipline (flush_to_ldisc on the unbound workqueue, an
    # ordinary SCHED_OTHER kworker). Any process on the machine can delay that worker by
    # ms, and the SCHED_FIFO loop then sits in D state inside read() (measured on the
    # emulated stage with perf sched_switch: 4326 switch-outs in 4 s all in n_tty_poll
    # -> __flush_work, gaps up to 6.5 ms, each an overrun; docs/benchmarks.md).
    # tty_wait = "fionread": FIONREAD does not wait for the worker, so the loop asks it
    # every POLL_S until the frame is there or the deadline has passed: a frame that the
    # kernel delivers late is a late frame (counted, tolerated up to
    # bad_frame_tolerance), never a late loop. On the loaded shared VM that turns runs
    # of late frames into sensor faults (docs/benchmarks.md, "What remains"), which is
    # why it is not the default yet.
    POLL_S = 20e-6

    def sample(self) -> int:
        """Trigger, read one frame; returns a FAULT_* code (tick-safe)."""
        if not self.trigger():
            return self.finish()
        perf = time.perf_counter
        if not self.fionread:
            rl, none = self._rl, self._none
            while not self.done:
                remaining = self.deadline - perf()
                if remaining <= 0.0:
                    break
                r, _, _ = select.select(rl, none, none, remaining)
                if r:
                    self.receive()
            return self.finish()
        sleep = time.sleep
        step = self.POLL_S
        while True:
            self.poll()
            if self.done:
                break
            remaining = self.deadline - perf()
            if remaining <= 0.0:
                break
            sleep(remaining if remaining < step else step)
        return self.finish()

    def poll(self) -> None:
        """Take in what the line discipline holds now, without waiting (FIONREAD, then
        read only if there is something): never blocks on the kernel's tty worker."""
        if self.done:
            return
        try:
            fcntl.ioctl(self._fd, termios.FIONREAD, self._inq, True)
        except OSError as exc:
            self._io_error(exc)
            return
        if self._inq[0] > 0:
            self.receive()

    def trigger(self) -> bool:
        """Take in late answers, write one 'P' and arm the deadline. False on an I/O error
        or a closed port (finish() then reports it)."""
        fd = self._fd
        self.done = False
        self.stale = False
        self._err = _NO_ERR
        self._code = -1
        if fd < 0:
            self._code = FAULT_SENSOR
            self.detail = D_CLOSED
            self.done = True
            return False
        p = self._parser
        # the board numbers every frame it sends: the answer to this trigger carries
        # `this_seq`; frames "behind" it answer earlier, timed-out triggers and are skipped
        this_seq = self._expected
        self._this_seq = this_seq
        if this_seq >= 0:
            self._expected = (this_seq + 1) & 0xFF
        try:
            fcntl.ioctl(fd, termios.FIONREAD, self._inq, True)
            if self._inq[0] > 0:
                self._iov[0] = p.tail()
                p.commit(os.readv(fd, self._iov))
            os.write(fd, REQ_POSITION)
        except OSError as exc:
            self._io_error(exc)
            return False
        self.deadline = time.perf_counter() + self._timeout_s
        self._take()
        return True

    def _io_error(self, exc: OSError | None = None) -> None:
        self.detail = D_RESET if exc is not None and exc.errno in _RESET_ERRNOS else D_IO
        self.bad_frames += 1
        self._code = FAULT_SENSOR
        self.done = True

    def receive(self) -> None:
        """The port is readable: read what is there and look for this trigger's frame."""
        if self.done:
            return
        p = self._parser
        try:
            self._iov[0] = p.tail()
            n = os.readv(self._fd, self._iov)
        except OSError as exc:
            self._io_error(exc)
            return
        if n == 0:
            # readable with nothing to read: the other end closed (a TCP link, a pty
            # whose emulator died); a fault now, not a timeout per tick until the tolerance
            self._io_error()
            self.detail = D_EOF
            return
        p.commit(n)
        self._take()

    def _take(self) -> None:
        p = self._parser
        this_seq = self._this_seq
        while p.next_frame():
            if not p.crc_ok:
                self._err = _E_CRC
                continue
            seq = p.seq
            gap = False
            if this_seq >= 0:
                d = (seq - this_seq) & 0xFF
                if d >= 128:
                    self.late_frames += 1    # answer to an earlier trigger
                    continue
                if d != 0:
                    gap = True               # frames lost, or the board skipped
            self._expected = (seq + 1) & 0xFF
            self.done = True
            status = p.status
            if not status & ST_BEAM_OK:
                self.detail = D_BEAM
                self.status = status
                self._code = FAULT_BEAM            # never tolerated
                return
            if status & ST_OVERFLOW:
                self.detail = D_OVERFLOW
                self._code = FAULT_SENSOR          # the count is wrong: never tolerated
                return
            if status & ST_NO_REF and self.cfg.require_reference:
                self.detail = D_NO_REF
                self._code = FAULT_SENSOR
                return
            if gap:
                self._err = _E_SEQ
            elif status & ST_GLITCH:
                self._err = _E_GLITCH
            else:
                self._err = _NO_ERR
                self.count = p.count
                self.status = status
                self.position_m = p.count * self.m_per_count
            return

    def finish(self) -> int:
        """This trigger's result: FAULT_NONE, FAULT_SENSOR or FAULT_BEAM."""
        if self._code >= 0:
            return self._code
        err = self._err
        if not self.done and err == _NO_ERR:
            err = _E_TIMEOUT
        self.done = True
        if err == _NO_ERR:
            self._consecutive_bad = 0
            return FAULT_NONE
        self.bad_frames += 1
        self._consecutive_bad += 1
        if self._consecutive_bad > self._tolerance:
            self.detail = self._over_detail[err]
            return FAULT_SENSOR
        self.detail = _BAD_DETAIL[err]
        self.stale = True                  # tolerated: position_m is the last good one
        return FAULT_NONE
