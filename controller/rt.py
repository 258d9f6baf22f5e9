"""Real-time clock of the service: absolute deadlines t0 + k T on CLOCK_MONOTONIC
(integer nanoseconds, so no drift), sleep until shortly before the deadline and spin
the last part; the overrun policy (skip missed periods, never burst); and the
best-effort real-time set-up (SCHED_FIFO, CPU affinity, mlockall, gc.freeze +
gc.disable), each step reported as applied or refused, never silently assumed.

`VirtualClock` has the same interface and never sleeps: tests drive lateness and
overruns through it deterministically.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import time
from typing import Any, Callable

_monotonic_ns = time.monotonic_ns  # CLOCK_MONOTONIC on Linux


class RtClock:
    """Absolute-deadline waits. `wait_until(deadline_ns) -> now_ns` after the deadline.

    Sleeps with time.sleep (clock_nanosleep underneath) until `spin_ns` before the
    deadline, then spins on the clock: the sleep's wake-up jitter is absorbed by the
    spin. Tick-safe: no allocation beyond ints.
    """

    def __init__(self, spin_s: float = 100e-6, now_ns: Callable[[], int] = _monotonic_ns,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.spin_ns = int(spin_s * 1e9)
        self.now_ns = now_ns
        self._sleep = sleep

    def wait_until(self, deadline_ns: int) -> int:
        now_ns = self.now_ns
        now = now_ns()
        rest = deadline_ns - self.spin_ns - now
        if rest > 0:
            self._sleep(rest * 1e-9)
        now = now_ns()
        while now < deadline_ns:
            now = now_ns()
        return now


class VirtualClock:
    """A clock for tests: time advances only by `wait_until` (jumping to the deadline
    plus any lateness queued with `add_lateness`) and by `advance()`; nothing sleeps."""

    def __init__(self, start_ns: int = 0) -> None:
        self.t_ns = int(start_ns)
        self._late: dict[int, int] = {}   # wait number -> extra ns
        self._waits = 0
        self.spin_ns = 0

    def now_ns(self) -> int:
        return self.t_ns

    def add_lateness(self, wait_index: int, late_s: float) -> None:
        """Make the wait_index-th call of wait_until (0-based) return late_s late."""
        self._late[int(wait_index)] = int(late_s * 1e9)

    def advance(self, dt_s: float) -> None:
        self.t_ns += int(dt_s * 1e9)

    def wait_until(self, deadline_ns: int) -> int:
        extra = self._late.pop(self._waits, 0)
        self._waits += 1
        if self.t_ns < deadline_ns:
            self.t_ns = deadline_ns
        self.t_ns += extra
        return self.t_ns


def schedule(k: int, now_ns: int, t0_ns: int, period_ns: int) -> tuple[int, int]:
    """Overrun policy (ros2_control's): tick k was due at t0 + k T; if we woke at or
    after the deadline of k + 1 (the whole period of k has passed), skip the missed
    periods and run the latest one that is due. Returns (k_run, skipped)."""
    if now_ns - (t0_ns + k * period_ns) >= period_ns:
        k_run = (now_ns - t0_ns) // period_ns
        return k_run, k_run - k
    return k, 0


# -- best-effort real-time set-up ---------------------------------------------------
MCL_CURRENT = 1
MCL_FUTURE = 2


def _mlockall() -> tuple[bool, str]:
    name = ctypes.util.find_library("c") or "libc.so.6"
    libc = ctypes.CDLL(name, use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        return False, f"mlockall failed: {os.strerror(err)} (errno {err}); raise RLIMIT_MEMLOCK or run with CAP_IPC_LOCK"
    return True, "MCL_CURRENT|MCL_FUTURE"


def setup_realtime(fifo_priority: int, cpu: int, mlockall: bool, gc_freeze: bool) -> list[dict[str, Any]]:
    """Apply what can be applied. Returns one record per step:
    {"step": ..., "applied": bool, "detail": ...}; the caller logs them."""
    out: list[dict[str, Any]] = []

    def rec(step: str, applied: bool, detail: str) -> None:
        out.append({"step": step, "applied": applied, "detail": detail})

    if cpu >= 0:
        try:
            os.sched_setaffinity(0, {cpu})
            rec("cpu_affinity", True, f"cpu {cpu}")
        except (OSError, ValueError) as exc:
            rec("cpu_affinity", False, f"cpu {cpu}: {exc}")
    else:
        rec("cpu_affinity", False, "not requested (cpu = -1)")
    if fifo_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
            rec("sched_fifo", True, f"priority {fifo_priority}")
        except (OSError, AttributeError) as exc:
            rec("sched_fifo", False, f"priority {fifo_priority}: {exc}")
    else:
        rec("sched_fifo", False, "not requested (fifo_priority = 0)")
    if mlockall:
        try:
            ok, detail = _mlockall()
        except OSError as exc:
            ok, detail = False, str(exc)
        rec("mlockall", ok, detail)
    else:
        rec("mlockall", False, "not requested")
    if gc_freeze:
        gc.collect()
        gc.freeze()
        gc.disable()
        rec("gc_freeze", True, f"gc.freeze() + gc.disable(); {gc.get_freeze_count()} objects frozen")
    else:
        rec("gc_freeze", False, "not requested")
    return out


def undo_realtime() -> None:
    """Back to normal scheduling (used before a slow shutdown step and by the bench)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    gc.enable()
