"""Step I of the design procedure (section 3.2): the open-loop current pulse, recorded
for design_from_record. One runner for both clocks: the real-time clock (absolute
deadlines t0 + k T) on a deployment's backend, the virtual clock on the in-process
stage; the supervisor checks every tick in both.

The loop per tick: wait for deadline k, read x, supervisor check (soft travel, current
clamp, sensor/actuator faults; no following error, the pulse has no reference), write
the pulse current. Lists are preallocated; nothing per tick but arithmetic and device
I/O. The applied current of the record is the written command delayed by
`delay_periods` (the z^-1 of eq. 3). Overruns follow the service's policy (skip missed
periods, never burst); the samples of skipped ticks are filled by interpolation after
the run, and a record with more than `max_overrun_fraction` of its ticks skipped is
refused (its timing would be distorted). A late first wake-up is not a skip: nothing
has been written yet, and the record starts at the first tick that ran. A tick whose
position is not a measurement (`axis.stale`: a bad frame within the driver's
tolerance, the last good position returned) is a missing sample too, interpolated the
same way, and more than `max_stale_fraction` of them refuse the record.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import os
import signal
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controller.design.procedure import PulsePlan
from controller.loop.supervisor import Limits, Supervisor
from controller.rt.clock import RtClock, VirtualClock, schedule
from controller.rt.setup import munlockall, setup_realtime, undo_realtime
from hal.errors import FAULT_NAMES, FAULT_NONE, DesignError
from hal.interfaces import Axis


class ExperimentAborted(DesignError):
    """The open-loop experiment stopped before the end of its record (a fault, a
    signal, an exception); the amplifier is disabled and no design is built.
    `fault` is the fault name (hal.errors.FAULT_NAMES) or the signal name."""

    def __init__(self, message: str, fault: str) -> None:
        super().__init__(message)
        self.fault = fault


@dataclass
class RtRecord:
    """The recorded experiment: t [s] (= k T at the deadlines), x [m], the applied
    current [A] (eq. 3 delay) and the command written [A]; timing accounting."""
    t_s: np.ndarray
    x_m: np.ndarray
    applied_a: np.ndarray
    command_a: np.ndarray
    ticks: int                   # deadlines in the record
    ticks_run: int               # ticks actually run (the others were skipped)
    overruns: int                # wake-ups at or after the next deadline
    skipped_ticks: int           # deadlines skipped by those overruns
    late_max_s: float            # largest lateness of a tick that ran
    start_m: float
    rt_report: list[dict[str, Any]] = field(default_factory=list)
    stale_samples: int = 0       # ticks whose position was the last good one (axis.stale), interpolated
    measured: np.ndarray | None = None   # False where x_m was filled in (skipped or stale)

    @property
    def overrun_fraction(self) -> float:
        return self.skipped_ticks / self.ticks if self.ticks else 0.0


def experiment_limits(limits: Limits, travel_limit_m: float) -> Limits:
    """The deployment's limits for an open-loop pulse: soft travel (the tighter of the
    deployment's and the design's travel limit) and current clamp/fault as configured;
    the following-error check is disabled (there is no reference to follow: the
    runner passes xr = x, and the limit is set to infinity so no value can trip it), and
    no travel margin (it is for a closed-loop overshoot at a commanded limit: an open-loop
    pulse has no target, the soft travel is where it must stop)."""
    return dataclasses.replace(limits, following_error_m=math.inf, travel_margin_m=0.0,
                               soft_travel_m=min(limits.soft_travel_m, travel_limit_m))


class StopRequest:
    """SIGINT/SIGTERM request a stop (the loop checks the flag every tick); the
    previous handlers come back on exit. Only in the main thread (else a no-op)."""

    def __init__(self) -> None:
        self.requested = False
        self.reason = ""
        self._old: dict[int, Any] = {}

    def _on_signal(self, signum: int, frame: Any) -> None:  # noqa: ARG002
        self.requested = True
        self.reason = signal.Signals(signum).name

    def __enter__(self) -> "StopRequest":
        try:
            for s in (signal.SIGINT, signal.SIGTERM):
                self._old[s] = signal.signal(s, self._on_signal)
        except ValueError:       # not the main thread
            pass
        return self

    def __exit__(self, *exc: Any) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old.clear()


def measure_position(axis: Axis, period_s: float, n: int = 25) -> float:
    """The table's position before the experiment (axis configured, inactive): the
    median of n samples one period apart (zero current written meanwhile). Raises
    DesignError on a sensor fault."""
    xs = []
    for _ in range(n):
        xs.append(axis.read())
        axis.write(0.0)
        if axis.fault_code != FAULT_NONE:
            raise ExperimentAborted(f"{axis.name}: {FAULT_NAMES.get(axis.fault_code, axis.fault_code)} fault "
                                    f"before the experiment: {axis.fault_detail}",
                                    FAULT_NAMES.get(axis.fault_code, str(axis.fault_code)))
        time.sleep(period_s)
    xs.sort()
    return float(xs[len(xs) // 2])


def run_open_loop(axis: Axis, plan: PulsePlan, period_s: float, limits: Limits, *,
                     clock: RtClock | VirtualClock | None = None, delay_periods: int = 1,
                     rt: Any = None, overrun_fault_count: int = 20, overrun_window_s: float = 1.0,
                     overrun_fault: bool = True, max_overrun_fraction: float = 0.03, start_m: float = 0.0,
                     stop: StopRequest | None = None, max_stale_fraction: float = 0.05) -> RtRecord:
    """Run the designed pulse on `axis` (configured, inactive) under `clock` (default
    RtClock) at `period_s`. `limits` are the supervisor's (see experiment_limits); `rt`
    is a controller.deploy_config.RtSection for the best-effort real-time set-up (None:
    none), undone afterwards. The amplifier is disabled with zero current on every
    exit. Raises ExperimentAborted on a fault or a stop request, DesignError if more
    than max_overrun_fraction of the ticks were skipped."""
    clock = clock if clock is not None else RtClock()
    stop = stop if stop is not None else StopRequest()
    n = int(round(plan.record_s / period_s))
    n_pulse = int(round(plan.duration_s / period_s))
    pulse_a = float(plan.current_a)
    nan = math.nan
    x = [nan] * n                 # preallocated: the tick only stores floats
    cmd = [0.0] * n
    sup = Supervisor(axis, limits, overrun_fault_count, overrun_window_s, overrun_fault)
    T = int(round(period_s * 1e9))
    wait = clock.wait_until
    now_ns = clock.now_ns
    read, write = axis.read, axis.write
    skip = getattr(axis, "skip", None)         # the sim backend's SimAxis.skip (hardware: real time passes)
    check, note_overrun, trip = sup.check, sup.note_overrun, sup.trip
    overruns = skipped = ran = stale = 0
    late_max = 0
    last_i = 0.0
    rt_report: list[dict[str, Any]] = []
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    aborted = ""
    try:
        if rt is not None:
            rt_report = setup_realtime(rt.fifo_priority, rt.cpu, rt.mlockall, rt.gc_freeze, rt.cpu_latency_us)
        axis.enable()
        t0 = now_ns() + T
        k = 0
        while k < n:
            if stop.requested:
                aborted = stop.reason
                break
            deadline = t0 + k * T
            now = wait(deadline)
            if ran == 0 and now - deadline >= T:
                # the first wake-up came late: nothing is written yet and the stage is at
                # rest, so the record starts now (no tick of the pulse is lost to it)
                t0 = deadline = now
            if now - deadline >= T:            # the whole period has passed: skip, do not burst
                k_run, n_skip = schedule(k, now, t0, T)      # the service's overrun policy
                overruns += 1
                skipped += n_skip
                note_overrun(k_run * period_s)
                j = k
                while j < k_run and j < n:     # the drive holds the last command meanwhile
                    cmd[j] = last_i
                    j += 1
                if skip is not None:           # a simulated stage lives through the gap too
                    skip(k_run - k)
                k = k_run
                if k >= n:
                    break
                deadline = t0 + k * T
            late = now - deadline
            if late > late_max:
                late_max = late
            xk = read()
            i = check(xk, xk, pulse_a if k < n_pulse else 0.0)   # xr = x: no following error
            write(i)
            if axis.fault_code != FAULT_NONE and sup.fault_code == FAULT_NONE:
                trip(axis.fault_code, axis.fault_detail)           # heard in write(): same tick
            if axis.stale:
                stale += 1                     # not a measurement: left NaN, interpolated after the run
            else:
                x[k] = xk
            cmd[k] = i
            last_i = i
            ran += 1
            if sup.fault_code != FAULT_NONE:
                break
            k += 1
    finally:
        axis.disable()
        if rt is not None:
            undo_realtime()
            gc.unfreeze()
            munlockall()
            if affinity is not None:
                try:
                    os.sched_setaffinity(0, affinity)
                except OSError:
                    pass
    code = sup.fault_code if sup.fault_code != FAULT_NONE else axis.fault_code
    if code != FAULT_NONE:
        name = FAULT_NAMES.get(code, str(code))
        detail = sup.fault_detail or axis.fault_detail
        raise ExperimentAborted(f"open-loop experiment aborted by a {name!r} fault ({detail}) after "
                                f"{ran} of {n} ticks; amplifier disabled, no design written", name)
    if aborted:
        raise ExperimentAborted(f"open-loop experiment interrupted by {aborted} after {ran} of {n} ticks; "
                                f"amplifier disabled, no design written", aborted)
    rec = _record(x, cmd, period_s, delay_periods, ticks_run=ran, overruns=overruns, skipped=skipped,
                  late_max_s=late_max * 1e-9, start_m=start_m, rt_report=rt_report)
    rec.stale_samples = stale
    if stale > max_stale_fraction * n:
        raise DesignError(f"refused to build a design: {stale} of {n} samples ({100 * stale / n:.1f} %) were "
                          f"the interferometer's last good position, not a measurement (bad frames within its "
                          f"bad_frame_tolerance: a device stall?; limit {100 * max_stale_fraction:g} %); repeat the experiment")
    if rec.overrun_fraction > max_overrun_fraction:
        raise DesignError(f"refused to build a design: {skipped} of {n} ticks ({100 * rec.overrun_fraction:.1f} %) "
                          f"were skipped by {overruns} deadline overruns (limit {100 * max_overrun_fraction:g} %); "
                          f"the record's timing would be distorted. Rerun on a quieter machine "
                          f"(see [rt]: SCHED_FIFO, cpu pinning)")
    return rec


def _record(x: list[float], cmd: list[float], period_s: float, delay_periods: int, *, ticks_run: int,
            overruns: int, skipped: int, late_max_s: float, start_m: float, rt_report: list) -> RtRecord:
    """The run's lists -> RtRecord: skipped and stale ticks' samples (NaN) interpolated, the applied current
    = the command delayed by `delay_periods` (eq. 3: i(k) = u(k - d))."""
    n = len(x)
    xa = np.asarray(x, dtype=float)
    ok = ~np.isnan(xa)
    if not ok.any():
        raise DesignError("open-loop experiment: no sample recorded")
    idx = np.arange(n)
    if not ok.all():      # skipped ticks: linear interpolation between the samples around them
        xa = np.interp(idx, idx[ok], xa[ok])
    c = np.asarray(cmd, dtype=float)
    d = int(delay_periods)
    applied = np.concatenate([np.zeros(d), c[:-d]]) if d > 0 else c.copy()
    return RtRecord(t_s=idx * period_s, x_m=xa, applied_a=applied, command_a=c, ticks=n, ticks_run=ticks_run,
                    overruns=overruns, skipped_ticks=skipped, late_max_s=late_max_s, start_m=start_m,
                    rt_report=rt_report, measured=ok)
