"""LuGre friction of the greased plastic bar (Canudas de Wit et al. 1995): Coulomb,
static (break-away) and Stribeck friction plus pre-sliding, the F_friction of eq. 1.

    dz/dt = v - sigma0 |v| z / g(v),   g(v) = Fc + (Fs - Fc) exp(-(v/vs)^2)
    F_friction = sigma0 z + sigma1 dz/dt

This module is the readable reference of the model (and the steady-state curves the
design tools use). `sim_backend.plant.FrictionStage` inlines exactly the same sub-step
arithmetic in its hot loop; tests check that the two agree.
"""

from __future__ import annotations

import math

from sim_backend.params import StageParams

#: exp(-x) for x beyond this is treated as 0 (e^-40 = 4e-18: below float resolution
#: of anything it multiplies here)
EXP_CUTOFF = 40.0


def stribeck_n(v_m_per_s: float, fc_n: float, fs_n: float, vs_m_per_s: float) -> float:
    """g(v) = Fc + (Fs - Fc) exp(-(v/vs)^2) [N], the steady sliding friction level."""
    w2 = (v_m_per_s / vs_m_per_s) ** 2
    if w2 > EXP_CUTOFF:
        return fc_n
    return fc_n + (fs_n - fc_n) * math.exp(-w2)


class LuGreFriction:
    """The LuGre model with the *effective* parameters of a StageParams (so the
    friction_x4 condition applies)."""

    def __init__(self, params: StageParams) -> None:
        self.fc_n = params.fc_eff_n
        self.fs_n = params.fs_eff_n
        self.vs_m_per_s = params.stribeck_velocity_m_per_s
        self.sigma0_n_per_m = params.bristle_stiffness_n_per_m
        self.sigma1_n_s_per_m = params.bristle_damping_n_s_per_m

    def g_n(self, v_m_per_s: float) -> float:
        return stribeck_n(v_m_per_s, self.fc_n, self.fs_n, self.vs_m_per_s)

    def bristle_steady_m(self, v_m_per_s: float) -> float:
        """z_ss = sign(v) g(v) / sigma0 (0 at v = 0)."""
        if v_m_per_s == 0.0:
            return 0.0
        z = self.g_n(v_m_per_s) / self.sigma0_n_per_m
        return z if v_m_per_s > 0.0 else -z

    def steady_state_n(self, v_m_per_s: float) -> float:
        """Friction force in steady sliding at speed v: sign(v) g(v) (dz/dt = 0)."""
        return self.sigma0_n_per_m * self.bristle_steady_m(v_m_per_s)

    def substep(self, z_m: float, v_m_per_s: float, h_s: float) -> tuple[float, float]:
        """Advance the bristle state over `h_s` at constant speed `v` with the exact
        solution of the (stiff, linear in z) LuGre equation:

            z <- z_ss + (z - z_ss) exp(-sigma0 |v| h / g(v))

        Returns (z_new [m], F_friction [N]) with dz/dt = (z_new - z) / h."""
        z_new = z_m
        if v_m_per_s != 0.0:
            g = self.g_n(v_m_per_s)
            z_ss = g / self.sigma0_n_per_m if v_m_per_s > 0.0 else -g / self.sigma0_n_per_m
            a = self.sigma0_n_per_m * abs(v_m_per_s) * h_s
            if a >= EXP_CUTOFF * g:
                z_new = z_ss
            else:
                z_new = z_ss + (z_m - z_ss) * math.exp(-a / g)
        f = self.sigma0_n_per_m * z_new + self.sigma1_n_s_per_m * (z_new - z_m) / h_s
        return z_new, f
