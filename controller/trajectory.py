"""Reference generators owned by the loop: xr(t) for step, smooth move, sine, buffered
trajectory and hold. `Reference.next(t_s)` is tick-safe (no allocation): segments are
preallocated objects and switching swaps a reference to one of them.

Times are loop times in s; positions in m.
"""

from __future__ import annotations

import math
from array import array
from typing import Sequence


class Segment:
    """One piece of reference. `sample(t_s)` is tick-safe; `done(t_s)` says when it
    ended (the reference then holds the final value)."""

    t0_s = 0.0
    final_m = 0.0

    def sample(self, t_s: float) -> float:  # pragma: no cover - abstract
        raise NotImplementedError

    def done(self, t_s: float) -> bool:
        return False

    def jumps_at(self, t_s: float) -> bool:
        """True on the sample where the segment itself is discontinuous."""
        return False


class Hold(Segment):
    def __init__(self, position_m: float) -> None:
        self.final_m = float(position_m)

    def sample(self, t_s: float) -> float:
        return self.final_m

    def done(self, t_s: float) -> bool:
        return True


class Step(Segment):
    """The paper's step input: xr jumps to `target_m` at `t0_s`."""

    def __init__(self, start_m: float, target_m: float, t0_s: float) -> None:
        self.start_m = float(start_m)
        self.final_m = float(target_m)
        self.t0_s = float(t0_s)

        self._jumped = False

    def sample(self, t_s: float) -> float:
        return self.final_m if t_s >= self.t0_s else self.start_m

    def done(self, t_s: float) -> bool:
        return t_s >= self.t0_s

    def jumps_at(self, t_s: float) -> bool:
        if self._jumped or t_s < self.t0_s:
            return False
        self._jumped = True
        return True


class Sine(Segment):
    """xr = offset + amplitude sin(2 pi f (t - t0)) for `cycles` periods (0: forever);
    then holds the offset."""

    def __init__(self, offset_m: float, amplitude_m: float, frequency_hz: float, t0_s: float, cycles: float = 0.0) -> None:
        self.final_m = float(offset_m)
        self.amplitude_m = float(amplitude_m)
        self.w_rad_per_s = 2.0 * math.pi * float(frequency_hz)
        self.t0_s = float(t0_s)
        self.t_end_s = self.t0_s + cycles / frequency_hz if cycles > 0 else math.inf

    def sample(self, t_s: float) -> float:
        if t_s < self.t0_s or t_s >= self.t_end_s:
            return self.final_m
        return self.final_m + self.amplitude_m * math.sin(self.w_rad_per_s * (t_s - self.t0_s))

    def done(self, t_s: float) -> bool:
        return t_s >= self.t_end_s


class Move(Segment):
    """Point-to-point move with a trapezoidal (or triangular) velocity profile limited
    by v_max and a_max."""

    def __init__(self, start_m: float, target_m: float, v_max_m_per_s: float, a_max_m_per_s2: float, t0_s: float) -> None:
        self.start_m = float(start_m)
        self.final_m = float(target_m)
        self.t0_s = float(t0_s)
        dist = abs(self.final_m - self.start_m)
        self.sign = 1.0 if self.final_m >= self.start_m else -1.0
        self.a = float(a_max_m_per_s2)
        v = float(v_max_m_per_s)
        if dist <= v * v / self.a:  # triangular: never reaches v_max
            v = math.sqrt(dist * self.a)
        self.v = v
        self.t_acc_s = v / self.a if self.a > 0 else 0.0
        self.t_flat_s = (dist - v * self.t_acc_s) / v if v > 0 else 0.0
        self.duration_s = 2.0 * self.t_acc_s + self.t_flat_s

    def sample(self, t_s: float) -> float:
        tau = t_s - self.t0_s
        if tau <= 0.0:
            return self.start_m
        if tau >= self.duration_s:
            return self.final_m
        a, v, ta = self.a, self.v, self.t_acc_s
        if tau < ta:
            s = 0.5 * a * tau * tau
        elif tau < ta + self.t_flat_s:
            s = 0.5 * a * ta * ta + v * (tau - ta)
        else:
            tr = self.duration_s - tau
            s = abs(self.final_m - self.start_m) - 0.5 * a * tr * tr
        return self.start_m + self.sign * s

    def done(self, t_s: float) -> bool:
        return t_s - self.t0_s >= self.duration_s


class Buffered(Segment):
    """Points played at spacing `dt_s` with linear interpolation, then hold the last."""

    def __init__(self, points_m: Sequence[float], dt_s: float, t0_s: float) -> None:
        # a float64 ndarray (from the front-end's packed bytes) is copied at memcpy speed;
        # indexing an array('d') gives plain floats in the tick
        if hasattr(points_m, "tobytes"):
            self.points = array("d")
            self.points.frombytes(points_m.astype("=f8", copy=False).tobytes())
        else:
            self.points = array("d", points_m)
        self.dt_s = float(dt_s)
        self.t0_s = float(t0_s)
        self.final_m = self.points[-1]
        self.n_last = len(self.points) - 1

    def sample(self, t_s: float) -> float:
        tau = (t_s - self.t0_s) / self.dt_s
        if tau <= 0.0:
            return self.points[0]
        j = int(tau)
        if j >= self.n_last:
            return self.final_m
        frac = tau - j
        p = self.points
        return p[j] + (p[j + 1] - p[j]) * frac

    def done(self, t_s: float) -> bool:
        return (t_s - self.t0_s) >= self.n_last * self.dt_s


class Reference:
    """The loop's setpoint generator: the active segment, swapped between ticks.

    `jump_m` is the size of a deliberate discontinuity of xr at this tick (a step
    input, or a switch to a segment that starts elsewhere), 0.0 otherwise; the loop
    passes it to the law so that the jump is not differentiated."""

    def __init__(self, position_m: float = 0.0) -> None:
        self.segment: Segment = Hold(position_m)
        self.last_m = float(position_m)
        self.jump_m = 0.0
        self._pending_jump = False

    def set(self, segment: Segment) -> None:
        self.segment = segment
        self._pending_jump = True    # the first sample of a new segment may jump

    def hold(self, position_m: float | None = None) -> None:
        self.set(Hold(self.last_m if position_m is None else position_m))

    def reset(self, position_m: float) -> None:
        """Hold `position_m` as if it had always been the reference (no jump): on
        enable, when the law starts from rest at the measured position."""
        self.segment = Hold(position_m)
        self.last_m = float(position_m)
        self.jump_m = 0.0
        self._pending_jump = False

    def next(self, t_s: float) -> float:
        seg = self.segment
        xr = seg.sample(t_s)
        jump = 0.0
        if self._pending_jump:
            self._pending_jump = False
            jump = xr - self.last_m
        if seg.jumps_at(t_s):
            jump = xr - self.last_m
        self.jump_m = jump
        self.last_m = xr
        return xr
