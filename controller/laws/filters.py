"""Small discrete filters used by the control laws, evaluated once per 400 us tick.

FilteredDerivative is the D(z) of eq. 3 (backward difference with a first-order
filter; filtered_derivative_series: the same over a recorded array); Biquad with the two Tustin constructors gives the second-order Q(z) and
Q(z)*s^2 of the PDDO disturbance observer (docs/control-laws.md "PDDO").
"""

from __future__ import annotations

import math


class FilteredDerivative:
    """D(z) = (z - 1) / ((T + Td) z - Td)            (eq. 3)

    y[k] = (Td * y[k-1] + v[k] - v[k-1]) / (T + Td)

    Units: output = input unit per second. Td = 0 gives the plain backward difference.
    """

    __slots__ = ("period_s", "td_s", "_a", "_b", "_v_prev", "_y_prev")

    def __init__(self, period_s: float, td_s: float) -> None:
        if not (period_s > 0.0) or not (td_s >= 0.0) or not math.isfinite(td_s):
            raise ValueError(f"FilteredDerivative: need period_s > 0 and td_s >= 0, got {period_s}, {td_s}")
        self.period_s = float(period_s)
        self.td_s = float(td_s)
        self._a = td_s / (period_s + td_s)   # weight of y[k-1]
        self._b = 1.0 / (period_s + td_s)    # weight of v[k] - v[k-1]
        self._v_prev = 0.0
        self._y_prev = 0.0

    def reset(self, v0: float = 0.0) -> None:
        """Start at rest at input v0: the first output for input v0 is 0."""
        self._v_prev = float(v0)
        self._y_prev = 0.0

    def shift_input(self, delta: float) -> None:
        """The input jumps by `delta` by definition (a step reference), not by motion:
        move the memory with it so that the jump is not differentiated (no kick)."""
        self._v_prev += delta

    def step(self, v: float) -> float:
        y = self._a * self._y_prev + self._b * (v - self._v_prev)
        self._v_prev = v
        self._y_prev = y
        return y


def filtered_derivative_series(v, period_s: float, td_s: float):
    """The same D(z) over a whole recorded series (numpy array in, array out), started
    at rest at v[0], for analysis and figures; not tick-safe (scipy.signal.lfilter)."""
    import numpy as np
    from scipy.signal import lfilter
    dv = np.diff(v, prepend=v[0])
    return lfilter([1.0], [period_s + td_s, -td_s], dv)


class Biquad:
    """Second-order discrete filter, direct form II transposed:

    H(z) = (b0 + b1 z^-1 + b2 z^-2) / (1 + a1 z^-1 + a2 z^-2)
    """

    __slots__ = ("b0", "b1", "b2", "a1", "a2", "_s1", "_s2")

    def __init__(self, b0: float, b1: float, b2: float, a1: float, a2: float) -> None:
        self.b0, self.b1, self.b2 = float(b0), float(b1), float(b2)
        self.a1, self.a2 = float(a1), float(a2)
        self._s1 = 0.0
        self._s2 = 0.0

    @property
    def dc_gain(self) -> float:
        return (self.b0 + self.b1 + self.b2) / (1.0 + self.a1 + self.a2)

    def reset(self, u0: float = 0.0) -> None:
        """Steady state for a constant input u0 (output = dc_gain * u0)."""
        y0 = self.dc_gain * u0
        self._s2 = self.b2 * u0 - self.a2 * y0
        self._s1 = self.b1 * u0 - self.a1 * y0 + self._s2

    def step(self, u: float) -> float:
        y = self.b0 * u + self._s1
        self._s1 = self.b1 * u - self.a1 * y + self._s2
        self._s2 = self.b2 * u - self.a2 * y
        return y

    def coefficients(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """(num, den) in descending powers of z, for the linear analysis."""
        return (self.b0, self.b1, self.b2), (1.0, self.a1, self.a2)


def _tustin_den(wq: float, zq: float, period_s: float) -> tuple[float, float, float]:
    # s = c (z-1)/(z+1), c = 2/T: c^2 (z-1)^2 + 2 zq wq c (z^2-1) + wq^2 (z+1)^2
    c = 2.0 / period_s
    a0 = c * c + 2.0 * zq * wq * c + wq * wq
    a1 = 2.0 * wq * wq - 2.0 * c * c
    a2 = c * c - 2.0 * zq * wq * c + wq * wq
    return a0, a1, a2


def _check_lowpass(wq: float, zq: float, period_s: float) -> None:
    if not (wq > 0.0 and zq > 0.0 and period_s > 0.0):
        raise ValueError(f"low-pass: need bandwidth, damping, period > 0, got {wq}, {zq}, {period_s}")


def tustin_lowpass2(bandwidth_rad_per_s: float, damping: float, period_s: float) -> Biquad:
    """Q(s) = wq^2 / (s^2 + 2 zq wq s + wq^2) by Tustin (no prewarping: wq T << 1)."""
    _check_lowpass(bandwidth_rad_per_s, damping, period_s)
    wq = bandwidth_rad_per_s
    a0, a1, a2 = _tustin_den(wq, damping, period_s)
    k = wq * wq / a0
    return Biquad(k, 2.0 * k, k, a1 / a0, a2 / a0)


def tustin_lowpass2_s2(bandwidth_rad_per_s: float, damping: float, period_s: float) -> Biquad:
    """Q(s) * s^2 = wq^2 s^2 / (s^2 + 2 zq wq s + wq^2) by Tustin: a filtered second
    derivative (proper because Q is second order). Output unit = input unit / s^2."""
    _check_lowpass(bandwidth_rad_per_s, damping, period_s)
    wq = bandwidth_rad_per_s
    c = 2.0 / period_s
    a0, a1, a2 = _tustin_den(wq, damping, period_s)
    k = wq * wq * c * c / a0
    return Biquad(k, -2.0 * k, k, a1 / a0, a2 / a0)
