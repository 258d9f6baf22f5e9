"""Real-time clock of the loop: absolute deadlines t0 + k T on CLOCK_MONOTONIC
(integer nanoseconds, so no drift), sleep until shortly before the deadline and spin
the last part; and the overrun policy (skip missed periods, never burst). The process
set-up (SCHED_FIFO, affinity, mlockall) is controller.rt.setup.

`VirtualClock` has the same interface and never sleeps: tests drive lateness and
overruns through it deterministically.
"""

from __future__ import annotations

import time
from typing import Callable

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
