"""The emulated stage: eq. 1 of the paper, M x'' = Kf i - cn x' - F_friction + F_dist,
with LuGre friction (sim_backend.friction), the +-6 A / +-40 V amplifier and the
1.24 nm interferometer (quantisation + optional gaussian noise).

Integration, in sub-steps of at most period_s / substeps: the stiff bristle state z is
advanced with the exact exponential solution for constant v, then v with the force of
the new z (semi-implicit / symplectic Euler on the (z, v) pair); x is the trapezoidal
quadrature of v (no force depends on x, so this only removes the half-sub-step lag of
x += v_new h: 5x smaller position error at the same cost). `advance()` is the hot path: flat float
arithmetic on locals, math.exp only.
"""

from __future__ import annotations

import math
import random

from sim_backend.friction import EXP_CUTOFF
from sim_backend.params import StageParams


class FrictionStage:
    """Plant + amplifier + sensor. Units: m, m/s, A, N, s.

    Attributes (read freely; `position_m`, `velocity_m_per_s`, `bristle_m` may also be
    set by tests and experiments to impose an initial state):
      position_m, velocity_m_per_s, bristle_m (LuGre z), friction_n (last
      sigma0 z + sigma1 dz/dt), applied_current_a (after the amplifier clamps),
      commanded_current_a, time_s (advanced by advance()), disturbance_force_n
      (F_dist, initialised from params, may be changed between advances).
    """

    def __init__(self, params: StageParams, period_s: float, seed: int = 0) -> None:
        p = params
        self.params = p
        self.seed = seed
        self._rng = random.Random(seed)
        self._gauss = self._rng.gauss
        # eq. 1 constants (effective values: the conditions mass_x2 / friction_x4)
        self._inv_m = 1.0 / p.m_eff_kg
        self._kf = p.force_constant_n_per_a
        self._cn = p.cn_eff_n_s_per_m
        # LuGre
        self._fc = p.fc_eff_n
        self._dfs = p.fs_eff_n - p.fc_eff_n
        self._inv_vs = 1.0 / p.stribeck_velocity_m_per_s
        self._s0 = p.bristle_stiffness_n_per_m
        self._inv_s0 = 1.0 / p.bristle_stiffness_n_per_m
        self._s1 = p.bristle_damping_n_s_per_m
        # amplifier: |i| <= I_lim and |R i + Ke v| <= V_lim
        self._ilim = p.current_limit_a
        r = p.coil_resistance_ohm
        if r > 0.0:
            self._vr = p.voltage_limit_v / r          # V_lim / R [A]
            self._kr = p.back_emf_v_s_per_m / r       # Ke / R [A s/m]
            # below this speed the voltage limit cannot bind for |i| <= I_lim
            if p.back_emf_v_s_per_m > 0.0:
                self._v_free = (p.voltage_limit_v - r * p.current_limit_a) / p.back_emf_v_s_per_m
            else:
                self._v_free = math.inf if p.voltage_limit_v >= r * p.current_limit_a else -1.0
        else:  # no resistance: the voltage limit does not constrain the current
            self._vr = 0.0
            self._kr = 0.0
            self._v_free = math.inf
        self._xmax = p.travel_limit_m
        # sensor
        self._res = p.sensor_resolution_m
        self._inv_res = 1.0 / p.sensor_resolution_m
        self._noise = p.sensor_noise_m
        self.disturbance_force_n = p.disturbance_force_n
        self.substeps = int(p.substeps)
        self.set_period(period_s)
        self.commanded_current_a = 0.0
        self._cmd = 0.0            # command after the current clamp
        self.applied_current_a = 0.0
        self.time_s = 0.0
        self.reset_state(p.initial_position_m)

    # -- set-up (not tick-safe) ----------------------------------------------------------
    def set_period(self, period_s: float) -> None:
        """Control period [s]; sub-steps are at most period_s / substeps long."""
        self.period_s = float(period_s)
        self._h_max = self.period_s / self.substeps if self.period_s > 0.0 else 0.0

    def reset_state(self, position_m: float = 0.0) -> None:
        """At rest at `position_m`, bristle relaxed (z = 0)."""
        self.position_m = float(position_m)
        self.velocity_m_per_s = 0.0
        self.bristle_m = 0.0
        self.friction_n = 0.0

    # -- hot path -------------------------------------------------------------------------
    def set_current(self, current_a: float) -> None:
        """New current command [A], effective immediately (the computation delay is the
        axis's job). NaN is treated as 0 (the amplifier would refuse it)."""
        self.commanded_current_a = current_a
        if current_a != current_a:
            current_a = 0.0
        ilim = self._ilim
        if current_a > ilim:
            current_a = ilim
        elif current_a < -ilim:
            current_a = -ilim
        self._cmd = current_a
        self.applied_current_a = self._amp(current_a, self.velocity_m_per_s)

    def _amp(self, i: float, v: float) -> float:
        """Voltage clamp |R i + Ke v| <= V_lim, then current clamp (not in the loop)."""
        if v > self._v_free or v < -self._v_free:
            hi = self._vr - self._kr * v
            lo = -self._vr - self._kr * v
            if i > hi:
                i = hi
            elif i < lo:
                i = lo
            ilim = self._ilim
            if i > ilim:
                i = ilim
            elif i < -ilim:
                i = -ilim
        return i

    def advance(self, dt_s: float) -> None:
        """Integrate eq. 1 over `dt_s` >= 0 [s] in equal sub-steps of at most
        period_s / substeps."""
        if dt_s <= 0.0:
            return
        h_max = self._h_max
        if h_max <= 0.0:
            n = self.substeps
        else:
            n = int(dt_s / h_max + 0.999999)
            if n < 1:
                n = 1
        h = dt_s / n
        inv_h = 1.0 / h
        exp = math.exp
        s0 = self._s0
        s1 = self._s1
        s0h = s0 * h
        inv_s0 = self._inv_s0
        fc = self._fc
        dfs = self._dfs
        inv_vs = self._inv_vs
        hm = h * self._inv_m
        h2 = 0.5 * h
        kf = self._kf
        cn = self._cn
        fd = self.disturbance_force_n
        cmd = self._cmd
        v_free = self._v_free
        vr = self._vr
        kr = self._kr
        ilim = self._ilim
        xmax = self._xmax
        cut = EXP_CUTOFF
        x = self.position_m
        v = self.velocity_m_per_s
        z = self.bristle_m
        f = self.friction_n
        i = cmd
        for _ in range(n):
            # LuGre bristle, exact for constant v over h (friction.LuGreFriction.substep)
            if v != 0.0:
                w2 = v * inv_vs
                w2 = w2 * w2
                g = fc if w2 > cut else fc + dfs * exp(-w2)
                if v > 0.0:
                    a = s0h * v
                    zs = g * inv_s0
                else:
                    a = -s0h * v
                    zs = -g * inv_s0
                if a >= cut * g:
                    zn = zs
                else:
                    zn = zs + (z - zs) * exp(-a / g)
                f = s0 * zn + s1 * (zn - z) * inv_h   # F_friction = sigma0 z + sigma1 dz/dt
                z = zn
            else:
                f = s0 * z
            # amplifier: |R i + Ke v| <= V_lim, |i| <= I_lim
            i = cmd
            if v > v_free or v < -v_free:
                hi = vr - kr * v
                if i > hi:
                    i = hi
                lo = -vr - kr * v
                if i < lo:
                    i = lo
                if i > ilim:
                    i = ilim
                elif i < -ilim:
                    i = -ilim
            # eq. 1: v with the force of the new z, x by trapezoid on v
            vn = v + (kf * i - cn * v - f + fd) * hm
            x += (v + vn) * h2
            v = vn
            if x > xmax:       # hard end stops
                x = xmax
                v = 0.0
            elif x < -xmax:
                x = -xmax
                v = 0.0
        self.position_m = x
        self.velocity_m_per_s = v
        self.bristle_m = z
        self.friction_n = f
        self.applied_current_a = i
        self.time_s += dt_s

    def measure(self) -> float:
        """Interferometer position [m]: round((x + noise) / resolution) * resolution.
        Each call is one new sample (one noise draw when sensor_noise_m > 0)."""
        if self._noise > 0.0:
            return round((self.position_m + self._gauss(0.0, self._noise)) * self._inv_res) * self._res
        return round(self.position_m * self._inv_res) * self._res

    def count(self) -> int:
        """Interferometer counts: round((x + noise) / resolution). One new sample."""
        if self._noise > 0.0:
            return round((self.position_m + self._gauss(0.0, self._noise)) * self._inv_res)
        return round(self.position_m * self._inv_res)
