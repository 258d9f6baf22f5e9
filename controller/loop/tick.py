"""The fixed-period control loop: the tick that the real-time service and the virtual
clock both run (docs/service.md, "The core's loop"):

    x = axis.read(); xr = reference.next(t); [law.ff_a = feedforward.current(ahead)];
    i = law.step(xr, x);
    i = supervisor.check(xr, x, i); axis.write(i); recorder.record(...)

The virtual clock (`run_virtual`) never sleeps: tick k is at t = k T exactly, so a run
is deterministic for a given plant seed.
"""

from __future__ import annotations

import time

from hal.errors import FAULT_ACTUATOR, FAULT_NONE, FAULT_SENSOR
from hal.interfaces import ACTIVE, Axis

from controller.laws.base import Law
from controller.laws.feedforward import Feedforward
from controller.loop.recorder import FLAG_ACTIVE, FLAG_CODE_SHIFT, FLAG_FAULT, FLAG_STALE, Recorder
from controller.loop.supervisor import Supervisor
from controller.loop.trajectory import Reference


class ControlLoop:
    def __init__(self, axis: Axis, law: Law, reference: Reference, supervisor: Supervisor,
                 recorder: Recorder, period_s: float, feedforward: Feedforward | None = None) -> None:
        self.axis = axis
        self.law = law
        self.reference = reference
        self.supervisor = supervisor
        self.recorder = recorder
        self.period_s = float(period_s)
        self.x_m = 0.0       # last measured position
        self.xr_m = 0.0      # last reference
        self.current_a = 0.0 # last current written
        self.k = -1          # last tick index run
        self.read_ns = 0     # how long the last tick's axis.read() took (the device exchange) [ns]
        self.now_ns = _monotonic_ns   # the clock read_ns is measured on (the service sets its own)
        self._unseen = 0         # periods since the law's last step, beyond one (bad frames, overruns)
        self._xr_seen_m = 0.0    # reference and position of the law's last step
        self._x_seen_m = 0.0
        self._feedback_a = 0.0   # its output without the feedforward (held while stale)
        self._jump_since_m = 0.0 # reference jumps since then (already given to the law)
        #: the longest the law may go without a measurement (stale positions and the
        #: periods skipped between them), in periods; beyond it a sensor fault. 0: no
        #: limit. The service sets it from [rt] max_stall_s: bad_frame_tolerance counts
        #: reads, and 25 stale reads each after an overrun were 310 ms blind (a review)
        self.max_blind_periods = 0
        self.stale_ticks = 0     # active ticks on a stale position since start (status `stale_ticks`)
        self.error: BaseException | None = None   # the exception an internal fault came from
        #: the sim backend's skip(n): real time passes for it only when told (hardware: None)
        self._skip = getattr(axis, "skip", None)
        #: optional feedforward from the reference (beyond the paper); on when .enabled
        self.feedforward: Feedforward | None = None
        if feedforward is not None:
            self.set_feedforward(feedforward, feedforward.enabled)

    # -- outside the tick ----------------------------------------------------------
    def enable(self) -> None:
        """Hold the present position and energise: no jump in reference or current."""
        self.reference.reset(self.x_m)
        self.law.reset(self.x_m, self.x_m)
        self._seen(self.x_m, self.x_m, 0.0)      # a gap of stale positions before does not carry over
        if self.feedforward is not None:
            self.feedforward.reset(self.x_m)
        self.axis.enable()

    def disable(self) -> None:
        self.axis.disable()
        self.current_a = 0.0                 # what the amplifier now carries (status `i`)
        self.reference.reset(self.x_m)
        self._seen(self.x_m, self.x_m, 0.0)

    def set_law(self, law: Law) -> None:
        """Switch the law bumplessly: the new law starts from the present error at rest
        with its integrator (NCTF) or observer (PDDO) seeded so that its first output is
        the current the stage is getting now (issue 11: a switch while holding against a
        constant force must not drop the holding current)."""
        law.reset(self.reference.last_m, self.x_m)
        law.ff_a = self.law.ff_a
        law.ff_dist_a = self.law.ff_dist_a
        law.seed_current(self.current_a if self.axis.state == ACTIVE else 0.0, self.reference.last_m, self.x_m)
        self.law = law
        # the new law starts here: a gap of stale positions it would be caught up over
        # starts here too (its first step() is at rest from this point)
        self._seen(self.reference.last_m, self.x_m, self.current_a - law.ff_a if self.axis.state == ACTIVE else 0.0)

    def set_feedforward(self, ff: Feedforward | None, enabled: bool) -> None:
        """Install / switch the feedforward (outside the tick). Switching on starts its
        friction model at rest at the present reference; off sets i_ff to 0."""
        if ff is None:
            if enabled:
                raise ValueError("feedforward: no feedforward design to switch on")
            self.feedforward = None
            self.law.ff_a = self.law.ff_dist_a = 0.0
            self.reference.set_preview(0.0)
            return
        if enabled and not ff.enabled:
            ff.reset(self.reference.last_m)
        ff.enabled = bool(enabled)
        self.feedforward = ff
        self.reference.set_preview(ff.lead_s if enabled else 0.0)
        if not enabled:
            ff.current_a = ff.disturbance_a = 0.0
            self.law.ff_a = self.law.ff_dist_a = 0.0

    @property
    def feedforward_on(self) -> bool:
        ff = self.feedforward
        return ff is not None and ff.enabled

    def _seen(self, xr_m: float, x_m: float, feedback_a: float) -> None:
        """The law stepped on (xr, x), or starts there (enable, disable, a law switch:
        the only ways into the active state): the start of any later gap."""
        self._unseen = 0
        self._xr_seen_m = xr_m
        self._x_seen_m = x_m
        self._feedback_a = feedback_a
        self._jump_since_m = 0.0

    # -- the tick -------------------------------------------------------------------
    def tick(self, k: int, late_s: float = 0.0, compute_s: float = 0.0, skipped: int = 0) -> float:
        """Run tick k (deadline t = k T), `skipped` periods after the previous tick ran
        (an overrun). Returns the current written [A]. Never raises: a device that fails
        (OSError) is a sensor or actuator fault, a non-finite reading a sensor fault,
        anything else an internal fault; each with zero current in this same tick."""
        t_s = k * self.period_s
        axis = self.axis
        sup = self.supervisor
        law = self.law
        ref = self.reference
        x = self.x_m
        xr = self.xr_m
        i = 0.0
        try:
            if skipped > 0 and self._skip is not None:
                self._skip(skipped)              # a simulated stage lives through the missed periods too
            now_ns = self.now_ns
            t_read = now_ns()
            try:
                x = axis.read()
            except OSError as exc:               # the transport is gone (broken pipe, closed port)
                _lost(sup, axis, FAULT_SENSOR, "interferometer", exc)
                x = self.x_m
            self.read_ns = now_ns() - t_read
            if not -_X_MAX_M < x < _X_MAX_M:     # NaN, inf, or absurd: not a position (also False for NaN)
                sup.trip(FAULT_SENSOR, _D_NONFINITE)
                x = self.x_m
            xr = ref.next(t_s)
            ff = self.feedforward
            if ff is not None and ff.enabled:
                law.ff_a = ff.current(ref.ahead)     # i_ff from xr, xr', xr'' ahead (controller.laws.feedforward)
                law.ff_dist_a = ff.disturbance_a
            if axis.state == ACTIVE and axis.fault_code == FAULT_NONE and sup.fault_code == FAULT_NONE:
                if ref.jump_m != 0.0:
                    law.reference_jump(ref.jump_m)   # a step input is not differentiated
                if axis.stale:
                    # a tolerated bad frame: x is the last good position, not a measurement.
                    # Hold the law's feedback current, let the feedforward follow the
                    # reference (it needs no measurement), step the law on the next good
                    # frame over the whole gap (docs/service.md, "A tolerated bad frame")
                    self._unseen += 1 + skipped
                    self.stale_ticks += 1
                    self._jump_since_m += ref.jump_m
                    i = self._feedback_a + law.ff_a
                    if 0 < self.max_blind_periods < self._unseen:
                        sup.trip(FAULT_SENSOR, _D_BLIND)       # sup.check() below then writes 0 A
                else:
                    missed = skipped + self._unseen
                    if missed > 0:                   # advance the law over the periods it did not see
                        law.catch_up(self._xr_seen_m, xr - ref.jump_m - self._jump_since_m, self._x_seen_m, x,
                                     missed, self.current_a)
                    i = law.step(xr, x)
                    self._seen(xr, x, i - law.ff_a)
            i = sup.check(xr, x, i, law.at_limit)
            try:
                axis.write(i)
            except OSError as exc:
                _lost(sup, axis, FAULT_ACTUATOR, "amplifier", exc)
                i = 0.0
            if axis.fault_code != FAULT_NONE and sup.fault_code == FAULT_NONE:
                # the actuator reported a fault in this write (EMCY, fault statusword,
                # missing TPDO1): make it safe in this same tick, not the next
                sup.trip(axis.fault_code, axis.fault_detail)
        except Exception as exc:  # noqa: BLE001 - a bug in a law or a driver: safe first, never out of the tick
            i = 0.0
            self.error = exc                     # reported by the service after write(), with its traceback
            try:
                sup.internal()
            except Exception:  # noqa: BLE001 - the axis itself fails to disable: nothing more to try here
                pass
        flags = FLAG_ACTIVE if axis.state == ACTIVE else 0
        if axis.stale:
            flags |= FLAG_STALE
        code = sup.fault_code
        if code != FAULT_NONE:
            flags |= FLAG_FAULT | (code << FLAG_CODE_SHIFT)
        self.recorder.record(k, t_s, xr, x, i, law.u_p1, law.u_p2, law.integral, law.ff_a, late_s, compute_s,
                             flags)
        self.x_m = x
        self.xr_m = xr
        self.current_a = i
        self.k = k
        return i


_monotonic_ns = time.monotonic_ns   # the clock of controller.rt.clock

#: beyond this a reading is not a position on any stage (and NaN fails the test too)
_X_MAX_M = 1.0
_D_NONFINITE = "non-finite or absurd position reading"
_D_BLIND = "no position measurement for longer than max_stall_s (stale frames and overruns)"


def _lost(sup: Supervisor, axis: Axis, code: int, device: str, exc: OSError) -> None:
    """A device transport is gone: that device's fault, and the axis notes the loss
    (the service names a stall that came from it by it). Not the hot path: once."""
    detail = f"{device} transport lost: {type(exc).__name__}: {exc}"
    sup.trip(code, detail)
    axis.note_lost(code, sup.fault_detail if sup.fault_code == code else detail)


def run_virtual(loop: ControlLoop, n_ticks: int, start_tick: int = 0) -> None:
    """Run n_ticks under the virtual clock (no sleeping, exact periods)."""
    tick = loop.tick
    for k in range(start_tick, start_tick + n_ticks):
        tick(k)
