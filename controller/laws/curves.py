"""Odd piecewise-linear curves for the NCT and the delta-block (design steps I-II).

f(x) = sign(x) * h(|x|), h linear between table points, held at its last value beyond
the table. The NCT is N(e) = -f_nct(e) and the delta-block A(e') = -f_delta(e')
(eq. 2; see controller/laws/design_data.py): the minus signs are applied by the law.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence


class OddCurve:
    """f(x) = sign(x) * h(|x|) with h through (xs, ys); xs[0] = ys[0] = 0, xs strictly
    increasing. Evaluation: one C-level bisect on a tuple and a few float operations."""

    __slots__ = ("xs", "ys", "_slopes", "_x_last", "_y_last")

    def __init__(self, xs: Sequence[float], ys: Sequence[float]) -> None:
        xs_t = tuple(float(v) for v in xs)
        ys_t = tuple(float(v) for v in ys)
        if len(xs_t) != len(ys_t) or len(xs_t) < 2:
            raise ValueError("OddCurve: xs and ys must have the same length >= 2")
        if xs_t[0] != 0.0 or ys_t[0] != 0.0:
            raise ValueError("OddCurve: the table must start at (0, 0)")
        if any(b <= a for a, b in zip(xs_t, xs_t[1:])):
            raise ValueError("OddCurve: xs must increase strictly")
        if not all(math.isfinite(v) for v in xs_t + ys_t):
            raise ValueError("OddCurve: table values must be finite")
        self.xs = xs_t
        self.ys = ys_t
        self._slopes = tuple((y1 - y0) / (x1 - x0) for x0, x1, y0, y1 in zip(xs_t, xs_t[1:], ys_t, ys_t[1:]))
        self._x_last = xs_t[-1]
        self._y_last = ys_t[-1]

    def h(self, a: float) -> float:
        """The positive half, for a >= 0."""
        if a >= self._x_last:
            return self._y_last
        k = bisect_right(self.xs, a) - 1          # xs[k] <= a < xs[k+1]
        return self.ys[k] + (a - self.xs[k]) * self._slopes[k]

    def __call__(self, x: float) -> float:
        # h inlined (this is on the hot path, twice per NCTF step)
        a = -x if x < 0.0 else x
        if a >= self._x_last:
            y = self._y_last
        else:
            xs = self.xs
            k = bisect_right(xs, a) - 1
            y = self.ys[k] + (a - xs[k]) * self._slopes[k]
        return -y if x < 0.0 else y

    def slope_at_origin(self) -> float:
        return self._slopes[0]
