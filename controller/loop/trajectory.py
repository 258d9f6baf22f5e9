"""Reference generators owned by the loop: xr(t) and its first two derivatives for
step, smooth move, sine, buffered trajectory and hold. `Reference.next(t_s)` is
tick-safe (no allocation): segments are preallocated objects, each writes position,
velocity and acceleration into a preallocated `Pva`, and switching swaps a reference
to one of them.

Derivatives: analytic for move (trapezoidal velocity) and sine; a clamped cubic spline
(C2, zero velocity at both ends) through the points of a buffered trajectory,
precomputed when the trajectory is accepted; zero for hold and step (a step is not
differentiated, see Law.reference_jump).

Times are loop times in s; positions in m, velocities in m/s, accelerations in m/s^2.
"""

from __future__ import annotations

import functools
import math
from array import array
from typing import TYPE_CHECKING, Sequence

if TYPE_CHECKING:                # numpy is imported where it is used: the tick never needs it
    import numpy as np


class Pva:
    """Position [m], velocity [m/s] and acceleration [m/s^2] of the reference at one
    instant; written in place by Segment.pva (tick-safe)."""

    __slots__ = ("p_m", "v_m_per_s", "a_m_per_s2")

    def __init__(self, p_m: float = 0.0) -> None:
        self.p_m = float(p_m)
        self.v_m_per_s = 0.0
        self.a_m_per_s2 = 0.0


class Segment:
    """One piece of reference. `pva(t_s, out)` and `sample(t_s)` are tick-safe;
    `done(t_s)` says when it ended (the reference then holds the final value)."""

    t0_s = 0.0
    final_m = 0.0

    def pva(self, t_s: float, out: Pva) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def sample(self, t_s: float) -> float:
        """Position only [m]."""
        out = self._scratch
        self.pva(t_s, out)
        return out.p_m

    @property
    def _scratch(self) -> Pva:
        s = self.__dict__.get("_pva_scratch")
        if s is None:
            s = self.__dict__["_pva_scratch"] = Pva()
        return s

    def done(self, t_s: float) -> bool:
        return False

    def jumps_at(self, t_s: float) -> bool:
        """True on the sample where the segment itself is discontinuous."""
        return False


class Hold(Segment):
    def __init__(self, position_m: float) -> None:
        self.final_m = float(position_m)

    def pva(self, t_s: float, out: Pva) -> None:
        out.p_m = self.final_m
        out.v_m_per_s = 0.0
        out.a_m_per_s2 = 0.0

    def done(self, t_s: float) -> bool:
        return True


class Step(Segment):
    """The paper's step input: xr jumps to `target_m` at `t0_s` (derivatives 0)."""

    def __init__(self, start_m: float, target_m: float, t0_s: float) -> None:
        self.start_m = float(start_m)
        self.final_m = float(target_m)
        self.t0_s = float(t0_s)

        self._jumped = False

    def pva(self, t_s: float, out: Pva) -> None:
        out.p_m = self.final_m if t_s >= self.t0_s else self.start_m
        out.v_m_per_s = 0.0
        out.a_m_per_s2 = 0.0

    def done(self, t_s: float) -> bool:
        return t_s >= self.t0_s

    def jumps_at(self, t_s: float) -> bool:
        if self._jumped or t_s < self.t0_s:
            return False
        self._jumped = True
        return True


class Sine(Segment):
    """xr = offset + amplitude sin(w (t - t0)), w = 2 pi f, for `cycles` periods
    (0: forever); then holds where the sine ended, offset + amplitude sin(2 pi cycles)
    (the offset for whole or half cycles: no jump for any real `cycles`).
    xr' = amplitude w cos(.), xr'' = -w^2 (xr - offset)."""

    def __init__(self, offset_m: float, amplitude_m: float, frequency_hz: float, t0_s: float, cycles: float = 0.0) -> None:
        self.offset_m = float(offset_m)
        self.amplitude_m = float(amplitude_m)
        self.w_rad_per_s = 2.0 * math.pi * float(frequency_hz)
        self.t0_s = float(t0_s)
        self.t_end_s = self.t0_s + cycles / frequency_hz if cycles > 0 else math.inf
        frac = float(cycles) % 1.0          # whole and half cycles end exactly at the offset
        self.final_m = (self.offset_m + self.amplitude_m * math.sin(2.0 * math.pi * frac)
                        if frac not in (0.0, 0.5) else self.offset_m)

    def pva(self, t_s: float, out: Pva) -> None:
        if t_s < self.t0_s or t_s >= self.t_end_s:
            out.p_m = self.offset_m if t_s < self.t0_s else self.final_m
            out.v_m_per_s = 0.0
            out.a_m_per_s2 = 0.0
            return
        w = self.w_rad_per_s
        ph = w * (t_s - self.t0_s)
        s = self.amplitude_m * math.sin(ph)
        out.p_m = self.offset_m + s
        out.v_m_per_s = self.amplitude_m * w * math.cos(ph)
        out.a_m_per_s2 = -w * w * s

    def done(self, t_s: float) -> bool:
        return t_s >= self.t_end_s


class Move(Segment):
    """Point-to-point move with a trapezoidal (or triangular) velocity profile limited
    by v_max and a_max: acceleration +-a_max or 0 (not jerk-limited)."""

    def __init__(self, start_m: float, target_m: float, v_max_m_per_s: float, a_max_m_per_s2: float, t0_s: float) -> None:
        self.start_m = float(start_m)
        self.final_m = float(target_m)
        self.t0_s = float(t0_s)
        dist = abs(self.final_m - self.start_m)
        self.distance_m = dist
        self.sign = 1.0 if self.final_m >= self.start_m else -1.0
        self.a = float(a_max_m_per_s2)
        v = float(v_max_m_per_s)
        if dist <= v * v / self.a:  # triangular: never reaches v_max
            v = math.sqrt(dist * self.a)
        self.v = v                   # peak speed reached [m/s]
        self.t_acc_s = v / self.a if self.a > 0 else 0.0
        self.t_flat_s = (dist - v * self.t_acc_s) / v if v > 0 else 0.0
        self.duration_s = 2.0 * self.t_acc_s + self.t_flat_s

    def pva(self, t_s: float, out: Pva) -> None:
        tau = t_s - self.t0_s
        if tau <= 0.0 or tau >= self.duration_s:
            out.p_m = self.start_m if tau <= 0.0 else self.final_m
            out.v_m_per_s = 0.0
            out.a_m_per_s2 = 0.0
            return
        a, v, ta, sg = self.a, self.v, self.t_acc_s, self.sign
        if tau < ta:                                  # accelerating
            s, sv, sa = 0.5 * a * tau * tau, a * tau, a
        elif tau < ta + self.t_flat_s:                # cruising
            s, sv, sa = 0.5 * a * ta * ta + v * (tau - ta), v, 0.0
        else:                                         # decelerating
            tr = self.duration_s - tau
            s, sv, sa = self.distance_m - 0.5 * a * tr * tr, a * tr, -a
        out.p_m = self.start_m + sg * s
        out.v_m_per_s = sg * sv
        out.a_m_per_s2 = sg * sa

    def done(self, t_s: float) -> bool:
        return t_s - self.t0_s >= self.duration_s


class Stop(Segment):
    """A decelerated stop: from position p0 and velocity v0 at t0, constant deceleration
    `a` to rest, then hold. p(tau) = p0 + v0 tau - sgn(v0) a tau^2 / 2 for
    0 <= tau <= |v0| / a (the safe stop when a controlling client is lost)."""

    def __init__(self, p0_m: float, v0_m_per_s: float, a_m_per_s2: float, t0_s: float) -> None:
        self.start_m = float(p0_m)
        self.v0 = float(v0_m_per_s)
        self.a = float(a_m_per_s2)
        self.t0_s = float(t0_s)
        self.sign = 1.0 if self.v0 >= 0.0 else -1.0
        self.duration_s = abs(self.v0) / self.a if self.a > 0.0 else 0.0
        self.final_m = self.start_m + 0.5 * self.v0 * self.duration_s      # stopping distance v0^2 / (2 a)

    def pva(self, t_s: float, out: Pva) -> None:
        tau = t_s - self.t0_s
        if tau >= self.duration_s:
            out.p_m, out.v_m_per_s, out.a_m_per_s2 = self.final_m, 0.0, 0.0
            return
        if tau < 0.0:
            tau = 0.0
        da = -self.sign * self.a
        out.p_m = self.start_m + tau * (self.v0 + 0.5 * da * tau)
        out.v_m_per_s = self.v0 + da * tau
        out.a_m_per_s2 = da

    def done(self, t_s: float) -> bool:
        return t_s - self.t0_s >= self.duration_s


def stop_deceleration(p_m: float, v_m_per_s: float, a_min_m_per_s2: float, segment: Segment,
                      soft_travel_m: float) -> float:
    """The deceleration of a safe stop [m/s^2]: at least `a_min`, at least the segment's
    own (a move stops at or before its target, a sine inside its envelope), and enough
    to come to rest inside the soft travel."""
    a = float(a_min_m_per_s2)
    if isinstance(segment, Move):
        a = max(a, segment.a)
    elif isinstance(segment, Sine):
        a = max(a, segment.amplitude_m * segment.w_rad_per_s ** 2)
    room = soft_travel_m - p_m if v_m_per_s > 0.0 else soft_travel_m + p_m
    if v_m_per_s != 0.0 and room > 0.0:
        a = max(a, v_m_per_s * v_m_per_s / (2.0 * room))
    return a


def spline_coefficients(points_m) -> "np.ndarray":
    """(4, n-1) float64 array: rows c0, c1, c2, c3 of the C2 cubic through the points
    at unit spacing with zero slope at both ends: on interval j, with u in [0, 1),
    p = c0 + c1 u + c2 u^2 + c3 u^3 (slopes in m per interval). The front-end computes
    it, so the core only copies it. Not tick-safe.

    The clamped cubic spline in Hermite form: the knot slopes s solve
    s[i-1] + 4 s[i] + s[i+1] = 3 (y[i+1] - y[i-1]), s[0] = s[n-1] = 0 (C2 at the
    knots), and on interval j, with dy = y[j+1] - y[j]:
    c1 = s[j], c2 = 3 dy - 2 s[j] - s[j+1], c3 = -2 dy + s[j] + s[j+1].
    The slopes by `_spline_slopes` in numpy (what scipy's CubicSpline(bc_type="clamped")
    gives, to 1e-14: tests/test_trajectory.py): 7.6 against 28.2 ms for 100k points
    (docs/benchmarks.md), and without scipy's import: the front-end answers nothing while
    it runs."""
    import numpy as np

    y = np.asarray(points_m, dtype=float)
    n = y.size
    if n < 2:
        raise ValueError(f"a spline needs at least 2 points, got {n}")
    s = np.zeros(n)
    if n > 2:
        s[1:-1] = _spline_slopes(y)
    out = np.empty((4, n - 1), dtype="<f8")
    out[0] = y[:-1]
    out[1] = s[:-1]
    dy = out[3]
    np.subtract(y[1:], y[:-1], out=dy)
    c2 = out[2]
    np.multiply(dy, 3.0, out=c2)
    c2 -= s[:-1]
    c2 -= s[:-1]
    c2 -= s[1:]
    dy *= -2.0                                       # c3 = -2 dy + s[j] + s[j+1]
    dy += s[:-1]
    dy += s[1:]
    return out


#: the root of r^2 + 4 r + 1 = 0 inside the unit circle: the tridiagonal (1, 4, 1) is
#: (-1/r)(1 - r z^-1)(1 - r z), so its inverse is a causal and an anticausal first-order
#: recursion with pole r, times -r (the B-spline prefilter, Unser et al. 1991)
_R = 3.0 ** 0.5 - 2.0
_BLOCK = 32                      # |r|^32 = 5e-19: a block's carry beyond the next is below float64


@functools.cache
def _recursion():
    """(L^T, tail): L^T[j, i] = r^(i-j) for i >= j (one block of the recursion as a
    matrix product), tail[i] = r^(i+1) (the previous block's last value into this one)."""
    import numpy as np
    j = np.arange(_BLOCK)
    lt = np.triu(_R ** np.clip(j[None, :] - j[:, None], 0, None))
    return lt, _R * lt[0]


def _causal(x) -> None:
    """x[i] += r x[i-1] along a C-contiguous array whose length is a multiple of _BLOCK,
    x[-1] = 0 before it, in place: in blocks, one matrix product and one carry from the
    previous block's last value (what that leaves out is r^_BLOCK of the value before)."""
    import numpy as np
    lt, tail = _recursion()
    b = x.reshape(-1, _BLOCK)
    b[...] = b @ lt
    b[1:] += np.multiply.outer(b[:-1, -1], tail)


def _spline_slopes(y):
    """The interior knot slopes of the clamped spline through y (len >= 3), as above.
    The interior system with s = 0 outside is the infinite one with the right side odd
    about both ends (method of images); its solution decays as r^k, so _BLOCK images
    at each end are exact to float64. Short systems: the Thomas algorithm."""
    import numpy as np
    m = y.size - 2
    K = _BLOCK
    if m <= 4 * K:
        b = (3.0 * (y[2:] - y[:-2])).tolist()
        c, d = [0.0] * m, [0.0] * m
        cp = dp = 0.0
        for i in range(m):
            cp = 1.0 / (4.0 - cp)
            dp = (b[i] - dp) * cp
            c[i], d[i] = cp, dp
        out, nxt = [0.0] * m, 0.0
        for i in range(m - 1, -1, -1):
            nxt = d[i] - c[i] * nxt
            out[i] = nxt
        return np.array(out)
    size = -(-(m + 2 * K + 2) // K) * K            # a multiple of the block
    ext = np.zeros(size)
    b = ext[K + 1:K + 1 + m]
    np.subtract(y[2:], y[:-2], out=b)
    b *= 3.0
    ext[:K] = b[K - 1::-1]
    ext[:K] *= -1.0                                # odd about index 0 (s = 0 there)
    ext[K + 2 + m:K + 2 + m + K] = b[:m - K - 1:-1]
    ext[K + 2 + m:K + 2 + m + K] *= -1.0           # odd about index m + 1
    _causal(ext)
    rev = ext[::-1].copy()                         # the anticausal pass, as a causal one
    _causal(rev)
    w = rev[::-1]
    out = w[K + 1:K + 1 + m]
    return out * -_R


def _darray(a):
    """float64 numbers -> something that indexes as plain floats in the tick: a 'd'
    memoryview (a trajectory slot in shared memory, controller.service.slots) as it is;
    for a numpy array, a 'd' memoryview of its memory (no copy if contiguous float64);
    for a list, an array('d')."""
    if isinstance(a, memoryview) and a.format == "d":
        return a
    if hasattr(a, "__array_interface__"):
        import numpy as np
        return memoryview(np.ascontiguousarray(a, dtype="=f8")).cast("B").cast("d")
    return array("d", (float(v) for v in a))


class Buffered(Segment):
    """Points played at spacing `dt_s` on a clamped cubic spline (C2: position,
    velocity and acceleration continuous; at rest at the first and the last point),
    then hold the last. The spline is computed here, when the trajectory is accepted."""

    def __init__(self, points_m: Sequence[float], dt_s: float, t0_s: float, coefficients=None) -> None:
        # from the front-end, points and coefficients are views into a trajectory slot
        # (controller.service.slots): nothing is copied, accepting costs O(1)
        self.points = _darray(points_m)
        self.dt_s = float(dt_s)
        self.t0_s = float(t0_s)
        self.final_m = self.points[-1]
        self.n_last = len(self.points) - 1
        c = spline_coefficients(points_m)[1:] if coefficients is None else coefficients
        if len(c) != 3 or len(c[0]) != self.n_last:
            raise ValueError(f"spline coefficients: need 3 rows (c1, c2, c3) of {self.n_last}, "
                             f"got {len(c)} x {len(c[0])}")
        self.c0 = self.points                      # c0 of interval j is point j
        self.c1, self.c2, self.c3 = (_darray(row) for row in c)
        self._inv_dt = 1.0 / self.dt_s
        self._inv_dt2 = self._inv_dt * self._inv_dt

    def pva(self, t_s: float, out: Pva) -> None:
        tau = (t_s - self.t0_s) * self._inv_dt
        if tau <= 0.0 or tau >= self.n_last:
            out.p_m = self.points[0] if tau <= 0.0 else self.final_m
            out.v_m_per_s = 0.0
            out.a_m_per_s2 = 0.0
            return
        j = int(tau)
        u = tau - j
        c1, c2, c3 = self.c1[j], self.c2[j], self.c3[j]
        out.p_m = self.c0[j] + u * (c1 + u * (c2 + u * c3))
        out.v_m_per_s = (c1 + u * (2.0 * c2 + 3.0 * u * c3)) * self._inv_dt
        out.a_m_per_s2 = (2.0 * c2 + 6.0 * u * c3) * self._inv_dt2

    def done(self, t_s: float) -> bool:
        return (t_s - self.t0_s) >= self.n_last * self.dt_s


class Reference:
    """The loop's setpoint generator: the active segment, swapped between ticks.

    After `next(t_s)`: `now` holds xr, xr', xr'' at t_s; `ahead` holds them at
    t_s + `preview_s` (the feedforward's look-ahead, controller.laws.feedforward; the same
    object as `now` while preview_s is 0).

    `jump_m` is the size of a deliberate discontinuity of xr at this tick (a step
    input, or a switch to a segment that starts elsewhere), 0.0 otherwise; the loop
    passes it to the law so that the jump is not differentiated."""

    def __init__(self, position_m: float = 0.0) -> None:
        self.segment: Segment = Hold(position_m)
        self.last_m = float(position_m)
        self.jump_m = 0.0
        self._pending_jump = False
        self.now = Pva(position_m)
        self._ahead = Pva(position_m)
        self.ahead = self.now
        self.preview_s = 0.0
        #: the segment that set() replaced, kept until release_retired(): freeing a large
        #: trajectory (the front-end's buffers, MBs unmapped) costs ~0.2 ms, which the core
        #: pays in the next period's slack instead of the one that accepted the new one
        self.retired: Segment | None = None

    def set_preview(self, preview_s: float) -> None:
        """Look-ahead of `ahead` [s] (not tick-safe)."""
        self.preview_s = float(preview_s)
        self.ahead = self._ahead if self.preview_s > 0.0 else self.now

    def set(self, segment: Segment) -> None:
        if self.retired is None:     # one kept; a second set() in the same period frees the first
            self.retired = self.segment
        self.segment = segment
        self._pending_jump = True    # the first sample of a new segment may jump

    def release_retired(self) -> None:
        """Drop the segment set() replaced (outside the tick: may free a trajectory)."""
        self.retired = None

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
        now = self.now
        seg.pva(t_s, now)
        if self.preview_s > 0.0:
            seg.pva(t_s + self.preview_s, self._ahead)
        xr = now.p_m
        jump = 0.0
        if self._pending_jump:
            self._pending_jump = False
            jump = xr - self.last_m
        if seg.jumps_at(t_s):
            jump = xr - self.last_m
        self.jump_m = jump
        self.last_m = xr
        return xr
