"""PD control with a discrete disturbance observer (the paper's PDDO-A / PDDO-B
comparison controllers, section 4 and Table 2; docs/control-laws.md "PDDO").

    i_PD  = Kp e + Kd e'                             e' = D{e}, D(z) of eq. 3
    d_hat = (Mn/Kfn) Qs2{x} - Q{i_prev - i_ffd}      lumped disturbance, in A
    i     = clamp(i_PD - d_hat + i_ff)                i_ff: feedforward, 0 unless switched on
(i_ffd: the disturbance part of i_ff, so that d_hat estimates what the feedforward's
model missed; with d the true disturbance and c = i_ffd, the net compensation is
-d + (1 - Q)(c + d): exact at low frequency whatever c, and c acts at once.)
Q(s) = wq^2/(s^2 + 2 zq wq s + wq^2); Q and Q*s^2 discretised by Tustin.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from config import bundled
from controller.laws.base import Law
from controller.laws.filters import FilteredDerivative, tustin_lowpass2, tustin_lowpass2_s2
from hal.config import rng
from hal import config as cfg

#: the bundled config/controllers.toml (package data of the `config` package)
DEFAULT_CONTROLLERS_TOML = bundled("controllers.toml")


@dataclass(frozen=True)
class PddoParams:
    kp_a_per_m: float = field(metadata=rng(0.0, 1e9, "PD proportional gain"))
    kd_a_s_per_m: float = field(metadata=rng(0.0, 1e7, "PD derivative gain"))
    #: derivative filter of e'. 0.5 ms: its pole (2000 rad/s) is 16x the fastest PD
    #: design frequency (PDDO-B, ~121 rad/s), so it hardly moves the PD poles, while
    #: one 1.24 nm count gives only 1.24e-9/0.9e-3 * Kd ~ 0.3 mA (docs/control-laws.md)
    td_s: float = field(default=0.5e-3, metadata=rng(0.0, 1.0, "derivative filter time constant"))
    #: Q bandwidth. 1000 rad/s: the smallest value for which PDDO-A and PDDO-B both keep a
    #: vector margin >= 0.5 and a phase margin >= 40 deg at nominal mass and at mass x2,
    #: with the 1-period computation delay (docs/control-laws.md, `nctf analyze`)
    observer_bandwidth_rad_per_s: float = field(default=1000.0, metadata=rng(1.0, 1e5, "DOB low-pass bandwidth wq"))
    observer_damping: float = field(default=0.7, metadata=rng(0.05, 10.0, "DOB low-pass damping zq"))
    nominal_mass_kg: float = field(default=10.5, metadata=rng(1e-3, 1e3, "Mn"))
    nominal_force_constant_n_per_a: float = field(default=6.12, metadata=rng(1e-3, 1e3, "Kfn"))


def load_pddo(path: str | Path, name: str) -> PddoParams:
    """One [name] table of a controllers TOML file, strictly (unknown keys fail)."""
    return cfg.load(PddoParams, path, section=name)


def load_pddo_all(path: str | Path = DEFAULT_CONTROLLERS_TOML,
                  names: tuple[str, ...] = ("pddo-a", "pddo-b")) -> dict[str, PddoParams]:
    return {n: load_pddo(path, n) for n in names}


class PddoLaw(Law):
    """PD + DOB. The observer is fed the previous step's *clamped* current (what the
    amplifier was asked for), so a saturated output cannot wind the observer up: d_hat
    keeps estimating the real disturbance, and the DOB's implicit integral action
    (1 - z^-1 Q) stays consistent with the applied current. No other anti-windup is
    needed (there is no explicit integrator).

    Telemetry: u_p1 = i_PD [A], u_p2 = d_hat [A], integral = 0.0 (no integrator).
    """

    def __init__(self, params: PddoParams, period_s: float, current_limit_a: float, name: str = "pddo") -> None:
        super().__init__(period_s, current_limit_a)
        self.name = name
        self.params = params
        self._kp = float(params.kp_a_per_m)
        self._kd = float(params.kd_a_s_per_m)
        self._d = FilteredDerivative(period_s, params.td_s)
        wq, zq = params.observer_bandwidth_rad_per_s, params.observer_damping
        self._q_i = tustin_lowpass2(wq, zq, period_s)        # Q on i_prev
        self._q_x = tustin_lowpass2_s2(wq, zq, period_s)     # Q s^2 on x
        self._m_over_kf = params.nominal_mass_kg / params.nominal_force_constant_n_per_a
        self._i_prev = 0.0
        self._ffd_prev = 0.0

    def reset(self, xr_m: float, x_m: float) -> None:
        self._d.reset(xr_m - x_m)
        self._q_x.reset(x_m)       # at rest at x_m: Q s^2 {x} = 0
        self._q_i.reset(0.0)
        self._i_prev = 0.0
        self._ffd_prev = 0.0
        self.u_p1 = self.u_p2 = self.integral = 0.0

    def seed_current(self, current_a: float, xr_m: float, x_m: float) -> None:
        # at rest d_hat = -Q{i_prev - ffd_prev} = -u0 in steady state, i = Kp e - d_hat + i_ff:
        # the u0 that gives current_a
        u0 = current_a - self._kp * (xr_m - x_m) - self.ff_a
        self._q_i.reset(u0)
        self._ffd_prev = self.ff_dist_a
        self._i_prev = u0 + self.ff_dist_a

    def hold_output(self, current_a: float) -> None:
        self._i_prev = current_a

    def reference_jump(self, delta_m: float) -> None:
        self._d.shift_input(delta_m)

    def step(self, xr_m: float, x_m: float) -> float:
        e = xr_m - x_m
        i_pd = self._kp * e + self._kd * self._d.step(e)                       # Kp e + Kd e'
        d_hat = self._m_over_kf * self._q_x.step(x_m) - self._q_i.step(self._i_prev - self._ffd_prev)  # Q[(Mn/Kfn) x'' - i]
        i = i_pd - d_hat + self.ff_a            # i_ff: 0.0 unless the feedforward is on
        lim = self.current_limit_a
        if i > lim:
            i = lim
            self.at_limit = True
        elif i < -lim:
            i = -lim
            self.at_limit = True
        else:
            self.at_limit = False
        self._i_prev = i
        self._ffd_prev = self.ff_dist_a
        self.u_p1 = i_pd
        self.u_p2 = d_hat
        return i
