"""The `hw` HAL backend: the laser interferometer (position y of eq. 1) and the CiA 402
VCM amplifier (current i of eq. 1) behind hal.interfaces.Axis.

`make_hw_axis(section)` takes the `[hw]` table of a deployment config (schema in
drivers.config). Start-up runs before the loop and raises HalError naming the device;
`read()`/`write()` are tick-safe and report problems through `fault_code`.

The tick overlaps the two devices' round trips: `read()` triggers the interferometer,
sends RPDO1 (the current written in the previous tick) and SYNC, then collects the
frame and the TPDO1 (one select() on both, or with tty_wait = "fionread" FIONREAD on
the tty every 20 us and select() on the CAN socket in between: Interferometer.POLL_S). The
drive applies the current at that SYNC, i.e. at the sampling instant of the next
period: eq. 3's one-period delay (u(k) computed from y(k) acts from t = (k+1) T). `write()` only stores the command.
"""

from __future__ import annotations

import select
import time
from typing import Any

from drivers.amplifier import D_BUS, D_LOST, D_STALLED, Amplifier
from drivers.amplifier import D_CLOSED as D_AMP_CLOSED
from drivers.config import HwConfig, hw_config
from drivers.device_lock import amplifier_lock, interferometer_lock
from drivers.interferometer import D_CLOSED as D_IFM_CLOSED
from drivers.interferometer import D_EOF, D_IO, D_RESET, Interferometer
from drivers import cia402_framing as f
from hal.errors import FAULT_NONE, HalError
from hal.interfaces import ACTIVE, UNCONFIGURED, Axis

_VIRTUAL_POLL_S = 20e-6     # a bus without a descriptor (python-can virtual): poll this often


class HwAxis(Axis):
    """Interferometer + amplifier. Units: m, A, s."""

    name = "hw"

    def __init__(self, cfg: HwConfig, bus_factory: Any = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.interferometer = Interferometer(cfg.interferometer)
        self.amplifier = Amplifier(cfg.amplifier, bus_factory=bus_factory)
        self._pending_a = 0.0        # written in tick k, sent at the SYNC of tick k+1 (eq. 3)
        self._rl: list[int] = []
        self._rl_ifm: list[int] = []
        self._rl_can: list[int] = []
        self._none: tuple = ()
        self._can_fd = -1
        self._ifm_lost = False       # its transport went away: reset reopens it
        self._amp_lost = False
        # one process per device, from configure to close (drivers.device_lock)
        self._locks = (interferometer_lock(cfg.interferometer, self.interferometer.device),
                       amplifier_lock(cfg.amplifier, self.amplifier.device))

    #: reset notes a position change beyond this across a fault (reset_note)
    POSITION_JUMP_NOTE_M = 10e-6

    # -- lifecycle -----------------------------------------------------------------------
    def _configure(self) -> None:
        cfg = self.cfg
        wait_s = max(cfg.interferometer.frame_timeout_s, cfg.amplifier.tpdo_deadline_s)
        if wait_s >= self.period_s:
            raise HalError(
                f"interferometer frame_timeout_s / amplifier tpdo_deadline_s = {wait_s * 1e6:.0f} us "
                f"leaves nothing of the {self.period_s * 1e6:.0f} us period", code="config", device=self.name)
        ifm, amp = self.interferometer, self.amplifier
        try:
            for lock in self._locks:             # before a byte goes to either device
                lock.acquire()
            ifm.open(self.period_s)
            ifm.identify()
            if cfg.interferometer.zero_on_configure:
                ifm.zero()
            ifm.check_status()
            ifm.check_timing()
            amp.open()
            amp.configure(self.period_s)
        except BaseException:
            amp.close()
            ifm.close()
            for lock in self._locks:
                lock.release()
            raise
        self._pending_a = 0.0
        self._ifm_lost = self._amp_lost = False
        self._take_fds()

    def _take_fds(self) -> None:
        ifm, amp = self.interferometer, self.amplifier
        self._can_fd = amp.fd
        self._rl = [ifm._fd, amp.fd] if amp.fd >= 0 else [ifm._fd]
        self._rl_ifm = [ifm._fd]
        self._rl_can = [amp.fd] if amp.fd >= 0 else []

    def _enable(self) -> None:
        self._pending_a = 0.0
        self.interferometer.resync()
        self.amplifier.enable_sequence()

    def _disable(self) -> None:
        self._pending_a = 0.0
        self.amplifier.disable()

    #: a reset that reopens a lost CAN transport waits at most this long for a drive
    #: that is still booting (the core is held meanwhile; the front-end gives up on a
    #: core silent for 2 s): reset again if it was not enough
    RECONNECT_BOOT_WAIT_S = 1.0

    def _reset(self) -> bool:
        try:
            return self._reset_devices()
        except Exception as exc:  # noqa: BLE001 - a device error is a refusal that names it, never internal
            self.fault_detail = f"reset: {type(exc).__name__}: {exc}"
            return False

    def _reopen_lost(self) -> bool:
        """A transport seen gone (port closed or EOF, connection reset, server stalled):
        open it again as configure() does, from the same config (a USB adapter plugged
        back, `nctf emulate` restarted). False with fault_detail when it is not back."""
        ifm, amp = self.interferometer, self.amplifier
        if self._ifm_lost:
            ifm.close()
            try:
                ifm.open(self.period_s)
                ifm.identify()
            except HalError as exc:
                ifm.close()
                self.fault_detail = f"the interferometer's link was lost and is not back: {exc}"
                return False
            self._ifm_lost = False
        if self._amp_lost:
            try:
                amp.open()
                amp.configure(self.period_s, boot_timeout_s=min(self.cfg.amplifier.boot_timeout_s,
                                                                self.RECONNECT_BOOT_WAIT_S))
            except HalError as exc:
                amp.close()
                self.fault_detail = f"the amplifier's link was lost and is not back: {exc}"
                return False
            self._amp_lost = False
        self._take_fds()
        return True

    def _reset_devices(self) -> bool:
        ifm, amp = self.interferometer, self.amplifier
        self._pending_a = 0.0
        self.reset_note = ""
        before_m = ifm.position_m                # the last good position, from before the fault
        reopened = self._ifm_lost
        if (self._ifm_lost or self._amp_lost) and not self._reopen_lost():
            return False
        try:
            ifm.wait_quiet()
            ifm.check_status()
            ifm.check_timing()
        except HalError as exc:
            self.fault_detail = str(exc)
            return False
        jump_m = ifm.position_m - before_m
        if abs(jump_m) > self.POSITION_JUMP_NOTE_M:
            # not refused (a table pushed back inside the travel by hand is the travel
            # fault's own remedy), but said: after a board power-cycle its zero is not
            # the stage's any more, and every position limit moved with it
            self.reset_note = (f"the interferometer's position changed by {jump_m * 1e3:+.6f} mm across the fault "
                               f"({before_m * 1e3:.6f} -> {ifm.position_m * 1e3:.6f} mm)"
                               + ("; its link was lost and reopened: if the board restarted, its zero is not the "
                                  "stage's any more (the soft travel limits moved with it): re-reference before "
                                  "moving" if reopened else ""))
        if not amp.fault_reset():
            self.fault_detail = (f"{amp.device}: {amp.reset_refusal}" if amp.reset_refusal else
                                 f"{amp.device}: still in fault ({amp._sw_text()}, {amp._emcy_text()})")
            return False
        ifm.resync()
        return True

    def _close(self) -> None:
        try:
            self.amplifier.close()
        finally:
            self.interferometer.close()
            for lock in self._locks:
                lock.release()

    # -- hot path --------------------------------------------------------------------------------
    def read(self) -> float:
        """One device exchange, both round trips overlapped: trigger the interferometer,
        RPDO1 (last written current, or zero + shutdown unless active) + SYNC, then the
        frame and the TPDO1. Returns the position [m]. Tick-safe. A timeout, bad frame or
        beam loss -> FAULT_SENSOR / FAULT_BEAM (and the last good position); EMCY, a fault
        statusword, a lost operational state or heartbeat, a missing TPDO1 -> FAULT_ACTUATOR."""
        ifm, amp = self.interferometer, self.amplifier
        state = self.state
        if state == UNCONFIGURED:
            return ifm.position_m
        ifm.trigger()
        if state == ACTIVE:
            acode = amp.send_cycle(f.CW_ENABLE_OPERATION, self._pending_a)
        else:
            acode = amp.send_cycle(f.CW_SHUTDOWN, 0.0)
        if ifm.fionread:
            self._wait_fionread(ifm, amp)
        else:
            self._wait_select(ifm, amp)
        icode = ifm.finish()
        self.stale = ifm.stale
        if acode == FAULT_NONE:
            acode = amp.finish()
        if icode != FAULT_NONE:
            self.set_fault(icode, ifm.detail)
            if ifm.detail is D_IO or ifm.detail is D_EOF or ifm.detail is D_RESET or ifm.detail is D_IFM_CLOSED:
                self.note_lost(icode, ifm.detail)
                self._ifm_lost = True
        if acode != FAULT_NONE:
            self.set_fault(acode, amp.detail)
            if amp.detail is D_LOST or amp.detail is D_STALLED or amp.detail is D_BUS or amp.detail is D_AMP_CLOSED:
                self.note_lost(acode, amp.detail)
                self._amp_lost = True
            amp.disable()
        return ifm.position_m

    def _wait_left_s(self, ifm: Interferometer, amp: Amplifier) -> float:
        """How long read() may still wait: up to the later deadline of whichever is still
        pending (<= 0: done). A virtual CAN bus (no fd) is polled here, in short steps."""
        now = time.perf_counter()
        wait = -1.0
        if not ifm.done:
            wait = ifm.deadline - now
        if not amp.tpdo_done:
            w = amp.deadline - now
            if w > wait:
                wait = w
            if self._can_fd < 0:
                amp.poll()
                if wait > _VIRTUAL_POLL_S:
                    wait = _VIRTUAL_POLL_S
        return wait

    def _wait_select(self, ifm: Interferometer, amp: Amplifier) -> None:
        """read()'s wait with tty_wait = "select": one select() on the tty and the CAN socket."""
        sel = select.select
        left = self._wait_left_s
        rl, rl_ifm, rl_can, none = self._rl, self._rl_ifm, self._rl_can, self._none
        can_fd = self._can_fd
        while True:
            wait = left(ifm, amp)
            if wait <= 0.0:
                break
            if ifm.done:
                r, _, _ = sel(rl_can, none, none, wait)
            elif amp.tpdo_done:
                r, _, _ = sel(rl_ifm, none, none, wait)
            else:
                r, _, _ = sel(rl, none, none, wait)
            for fd in r:
                if fd == can_fd:
                    amp.poll()
                else:
                    ifm.receive()

    def _wait_fionread(self, ifm: Interferometer, amp: Amplifier) -> None:
        """read()'s wait with tty_wait = "fionread": the tty asked with FIONREAD every
        POLL_S, never select()ed (Interferometer.POLL_S says why), the CAN socket
        select()ed in between."""
        sel = select.select
        sleep = time.sleep
        left = self._wait_left_s
        rl_can, none = self._rl_can, self._none
        can_fd = self._can_fd
        ifm_step = ifm.POLL_S
        while True:
            if not ifm.done:
                ifm.poll()
            wait = left(ifm, amp)
            if wait <= 0.0:
                break
            if not ifm.done and wait > ifm_step:
                wait = ifm_step
            if amp.tpdo_done or can_fd < 0:
                sleep(wait)
            elif sel(rl_can, none, none, wait)[0]:
                amp.poll()

    def write(self, current_a: float) -> None:
        """Store this tick's current [A]: it goes out with the next read()'s SYNC (eq. 3's
        one-period delay). Tick-safe. Unless active: zero."""
        self._pending_a = current_a if self.state == ACTIVE else 0.0

    # -- diagnostics ------------------------------------------------------------------------------------
    def counters(self) -> dict[str, int]:
        """What the devices did late or not at all, since start (cheap: the service's
        status carries it): frames that timed out or were bad, late answers skipped,
        TPDO1s missed."""
        ifm, amp = self.interferometer, self.amplifier
        return {"bad_frames": ifm.bad_frames, "late_frames": ifm.late_frames, "missed_tpdo": amp.missed_tpdo}

    # -- diagnostics (not tick-safe) ----------------------------------------------------------------
    def describe(self) -> dict[str, Any]:
        ifm, amp = self.interferometer, self.amplifier
        return {
            "interferometer": ifm.device, "identity": ifm.identity, "m_per_count": ifm.m_per_count,
            "bad_frames": ifm.bad_frames, "late_frames": ifm.late_frames,
            "amplifier": amp.device, "statusword": amp.statusword, "nmt_state": amp.nmt_state,
            "last_emcy": amp.last_emcy_code, "emcy_warnings": amp.warnings, "missed_tpdo": amp.missed_tpdo,
            "drive": None if amp.report is None else amp.report.lines(),
        }


def make_hw_axis(section: dict[str, Any], **kwargs: Any) -> HwAxis:
    """Factory of the `hw` backend (hal.registry). `section` is the `[hw]` table;
    kwargs: `where` (config file name for messages), `bus_factory` (tests); `seed` and
    `params`, which the registry may pass to every backend, mean nothing to hardware."""
    where = kwargs.pop("where", "[hw]")
    bus_factory = kwargs.pop("bus_factory", None)
    kwargs.pop("seed", None)
    kwargs.pop("params", None)
    if kwargs:
        raise TypeError(f"make_hw_axis: unknown arguments {sorted(kwargs)}")
    return HwAxis(hw_config(section, where), bus_factory=bus_factory)
