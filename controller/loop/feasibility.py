"""Is a commanded motion one the amplifier can drive? The move / sine / trajectory
acceptance check of the service (issue 14, item 3), from the plant the design
procedure identified, not only from the fixed [commands] ranges.

A reference with speed v and acceleration a needs, by eq. 1 with the identified
friction (controller.laws.feedforward, FF-1/FF-2 at their largest),

    i_need(v, a) = (|a| + alpha |v| + f_max) / K,   f_max = max(fs, fc)

(the bristle damping d1 dz/dt of FF-2 is left out: it acts only while the contact
builds up after a reversal, at low speed, and is 0 in steady sliding)

and is accepted when i_need <= fraction * [limits] current_clamp_a at every instant:
the rest of the current (20 % by default, [commands] current_fraction) is left to the
feedback law for what the model does not know (mass, friction changes). Without a
[feedforward] table in the design file only K is known: alpha and friction count 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.laws.feedforward import FeedforwardDesign


@dataclass(frozen=True)
class Feasibility:
    gain_m_per_s2_per_a: float       # K
    alpha_1_per_s: float             # cn/M
    friction_m_per_s2: float         # f_max, friction per unit mass at its largest
    damping_1_per_s: float           # d1, the bristle damping per unit mass
    current_clamp_a: float
    fraction: float                  # share of the clamp the reference may use
    source: str                      # where K and friction come from (in the messages)

    @classmethod
    def from_design(cls, gain_m_per_s2_per_a: float, ffd: FeedforwardDesign | None, current_clamp_a: float,
                    fraction: float) -> "Feasibility":
        if ffd is None:
            return cls(gain_m_per_s2_per_a, 0.0, 0.0, 0.0, current_clamp_a, fraction,
                       f"K = {gain_m_per_s2_per_a:.4g} m/s^2/A of the design; no identified friction")
        f = max(ffd.static_m_per_s2, ffd.coulomb_m_per_s2)
        return cls(ffd.gain_m_per_s2_per_a, ffd.alpha_1_per_s, f, ffd.presliding_damping_1_per_s, current_clamp_a,
                   fraction, f"identified K = {ffd.gain_m_per_s2_per_a:.4g} m/s^2/A, alpha = "
                             f"{ffd.alpha_1_per_s:.3g} 1/s, friction {f:.3g} m/s^2")

    @property
    def current_budget_a(self) -> float:
        return self.fraction * self.current_clamp_a

    def current_needed_a(self, v_m_per_s, a_m_per_s2):
        """i_need(v, a) [A] (floats or arrays)."""
        return (np.abs(a_m_per_s2) + self.alpha_1_per_s * np.abs(v_m_per_s)
                + self.friction_m_per_s2) / self.gain_m_per_s2_per_a

    def max_accel_m_per_s2(self, v_m_per_s: float) -> float:
        """The largest |a| accepted at speed v."""
        return (self.current_budget_a * self.gain_m_per_s2_per_a - self.friction_m_per_s2
                - self.alpha_1_per_s * abs(v_m_per_s))

    def refusal(self, what: str, v_m_per_s: float, a_m_per_s2: float) -> str | None:
        """None if (v, a) fits, else the out_of_range message naming the limit."""
        need = float(self.current_needed_a(v_m_per_s, a_m_per_s2))
        if need <= self.current_budget_a:
            return None
        return (f"{what}: acceleration {abs(a_m_per_s2):.4g} m/s^2 at {abs(v_m_per_s):.4g} m/s needs "
                f"{need:.3g} A, above the amplifier budget {self.current_budget_a:.3g} A "
                f"({100 * self.fraction:.0f} % of [limits] current_clamp_a = {self.current_clamp_a:g} A; the rest is "
                f"the feedback's margin): at most {max(0.0, self.max_accel_m_per_s2(v_m_per_s)):.4g} m/s^2 at this "
                f"speed ({self.source})")

    def check_move(self, v_peak_m_per_s: float, a_m_per_s2: float) -> str | None:
        """A trapezoidal move: the largest need is at the end of the acceleration, at v_peak."""
        return self.refusal("move", v_peak_m_per_s, a_m_per_s2)

    def check_sine(self, amplitude_m: float, frequency_hz: float) -> str | None:
        """A sine: |v| and |a| are never both at their peaks; check the whole period."""
        w = 2.0 * np.pi * frequency_hz
        ph = np.linspace(0.0, 0.5 * np.pi, 64)
        need = self.current_needed_a(amplitude_m * w * np.cos(ph), amplitude_m * w * w * np.sin(ph))
        j = int(np.argmax(need))
        return self.refusal("sine", float(amplitude_m * w * np.cos(ph[j])), float(amplitude_m * w * w * np.sin(ph[j])))

    def check_spline(self, c1, c2, c3, dt_s: float) -> str | None:
        """A buffered trajectory's spline (trajectory.spline_coefficients): checked at 9 points
        of every interval (the acceleration is linear in an interval, so its extremes are
        at the ends; the speed's peak lies between)."""
        c1, c2, c3 = (np.asarray(c, dtype=float) for c in (c1, c2, c3))
        c2x2 = 2.0 * c2
        # one sample point at a time over all intervals, in place in two buffers of n:
        # not an (n, 9) broadcast (its 7 MB temporaries took 52 ms for 100k points on this
        # VM, while the front-end answers nothing, an estop neither). current_needed_a's
        # formula written out in place (calling it allocates three arrays per point: 18
        # against 13-15 ms); the same operations in the same order as it and the grid, so
        # the same numbers, and the same interval named (the first of the largest, as
        # argmax over (n, 9) took it)
        v = np.empty_like(c1)
        a = np.empty_like(c1)
        alpha, fric, gain = self.alpha_1_per_s, self.friction_m_per_s2, self.gain_m_per_s2_per_a
        dt2 = dt_s * dt_s
        best, best_j, best_u = -np.inf, 0, 0.0
        for u in np.linspace(0.0, 1.0, 9):
            np.multiply(3.0 * u, c3, out=v)              # v = (c1 + u (2 c2 + 3 u c3)) / dt
            v += c2x2
            v *= u
            v += c1
            v /= dt_s
            np.multiply(6.0 * u, c3, out=a)              # a = (2 c2 + 6 u c3) / dt^2
            a += c2x2
            a /= dt2
            np.abs(a, out=a)                             # need = (|a| + alpha |v| + f) / K
            np.abs(v, out=v)
            v *= alpha
            a += v
            a += fric
            a /= gain
            j = int(np.argmax(a))
            if a[j] > best or (a[j] == best and j < best_j):
                best, best_j, best_u = a[j], j, u
        u = best_u
        v = (c1[best_j] + u * (c2x2[best_j] + 3.0 * u * c3[best_j])) / dt_s
        a = (c2x2[best_j] + 6.0 * u * c3[best_j]) / (dt_s * dt_s)
        return self.refusal(f"trajectory (spline interval {best_j})", float(v), float(a))
