"""Preallocated per-tick record of the loop (the LinuxCNC-style trace the tests check
invariants on). A ring of `capacity` ticks; `record()` is tick-safe (writes floats
into numpy arrays that exist before the loop starts).
"""

from __future__ import annotations

import numpy as np

#: channel -> (dtype, unit): the one list of the telemetry channels, in wire order; the
#: protocol's tlm batches (controller.service.protocol.TLM_DTYPES) and recorded files
#: (tools/record.py) take it from here, docs/protocol.md's table is checked against it
#: (tests/test_single_source.py)
CHANNELS: dict[str, tuple[str, str]] = {
    "k": ("<i8", "tick index"),
    "t": ("<f8", "s, loop time of the tick's deadline"),
    "xr": ("<f8", "m, reference"),
    "x": ("<f8", "m, measured position"),
    "e": ("<f8", "m, xr - x"),
    "i": ("<f8", "A, current command written"),
    "u_p1": ("<f8", "m/s, e' - e'_NCT (NCTF) / PD current (PDDO, A)"),
    "u_p2": ("<f8", "m/s, lambda (e'' - e''_delta) (AR-CM) / observer estimate (PDDO, A)"),
    "integral": ("<f8", "A, integral term"),
    "i_ff": ("<f8", "A, feedforward current inside i (controller.laws.feedforward; 0 when off)"),
    "late": ("<f8", "s, wake-up lateness"),
    "compute": ("<f8", "s, compute time of the tick"),
    "flags": ("<u4", "bit 0 active, bit 1 fault, bit 2 overrun skipped before, bit 3 stale position, bits 8-15 fault code"),
}

#: bits of the `flags` channel
FLAG_ACTIVE = 1
FLAG_FAULT = 2
FLAG_OVERRUN = 4          # periods were skipped just before this tick
FLAG_STALE = 8            # x is the last good position (a bad frame within the driver's tolerance)
FLAG_CODE_SHIFT = 8       # bits 8-15: the fault code (hal.errors)
FLAG_CODE_MASK = 0xFF << FLAG_CODE_SHIFT


class Recorder:
    def __init__(self, capacity: int) -> None:
        self.capacity = int(capacity)
        self.arrays = {name: np.zeros(self.capacity, dtype=dt) for name, (dt, _) in CHANNELS.items()}
        a = self.arrays
        # bound references so record() does no dict lookups
        self._k, self._t, self._xr, self._x, self._e = a["k"], a["t"], a["xr"], a["x"], a["e"]
        self._i, self._p1, self._p2, self._int, self._ff = a["i"], a["u_p1"], a["u_p2"], a["integral"], a["i_ff"]
        self._late, self._comp, self._flags = a["late"], a["compute"], a["flags"]
        self.count = 0  # ticks recorded in total (the ring index is count % capacity)

    def record(self, k: int, t_s: float, xr_m: float, x_m: float, i_a: float, u_p1: float, u_p2: float,
               integral_a: float, i_ff_a: float, late_s: float, compute_s: float, flags: int) -> None:
        j = self.count % self.capacity
        self._k[j] = k
        self._t[j] = t_s
        self._xr[j] = xr_m
        self._x[j] = x_m
        self._e[j] = xr_m - x_m
        self._i[j] = i_a
        self._p1[j] = u_p1
        self._p2[j] = u_p2
        self._int[j] = integral_a
        self._ff[j] = i_ff_a
        self._late[j] = late_s
        self._comp[j] = compute_s
        self._flags[j] = flags
        self.count += 1

    def trace(self) -> dict[str, np.ndarray]:
        """Copies of the recorded ticks in time order (not tick-safe)."""
        n = min(self.count, self.capacity)
        start = self.count - n
        idx = (np.arange(start, self.count) % self.capacity)
        return {name: arr[idx].copy() for name, arr in self.arrays.items()}
