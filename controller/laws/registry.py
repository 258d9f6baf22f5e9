"""Control laws by protocol name, and the paper's nominal NCTF design (a fallback and
test design built analytically from Table 1 instead of the open-loop experiment of
design step I; section 3.2 I-IV, eq. 2)."""

from __future__ import annotations


from controller.laws.base import LAW_NAMES, Law
from controller.laws.design_data import NctfDesign, pi_gains, stopping_distance_m
from hal.errors import ConfigError

# LAW_NAMES is defined in controller.laws.base (imported above) and re-exported here


def make_law(name: str, *, design: NctfDesign, pddo: dict, period_s: float, current_limit_a: float) -> Law:
    """Build law `name`. `pddo` maps "pddo-a"/"pddo-b" to PddoParams
    (controller.laws.pddo.load_pddo_all reads them from config/controllers.toml)."""
    if name in ("ar-cm", "cm"):
        from controller.laws.nctf import NctfLaw
        return NctfLaw(design, period_s, current_limit_a, accel_reference=(name == "ar-cm"))
    if name in ("pddo-a", "pddo-b"):
        from controller.laws.pddo import PddoLaw
        if name not in pddo:
            raise ConfigError(f"law {name!r}: no [{name}] parameters given (have: {', '.join(sorted(pddo)) or 'none'})")
        return PddoLaw(pddo[name], period_s, current_limit_a, name=name)
    raise ConfigError(f"unknown control law {name!r}; known laws: {', '.join(LAW_NAMES)}")


_stopping_distance_m = stopping_distance_m   # the one definition is controller.laws.design_data's


def paper_design(
    *,
    beta_1_per_s: float = 110.0,
    n: int = 3,
    zeta: float = 0.565,
    wn_rad_per_s: float = 45.74,
    mass_kg: float = 10.5,
    force_constant_n_per_a: float = 6.12,
    viscous_n_s_per_m: float = 9.3,
    coulomb_n: float = 0.35,
    v_max_m_per_s: float = 30e-3,
    points: int = 48,
) -> NctfDesign:
    """The paper's linearised numbers with an analytic NCT / delta-block.

    NCT: free deceleration M v' = -cn v - Fc gives the stopping distance
    s(v) = (M/cn)(v - (Fc/cn) ln(1 + cn v/Fc)); h = s^-1 up to v_max, replaced near the
    origin by the line beta*s up to where the line meets the curve (e_L ~ 5.5 um).
    delta-block (eq. 2): along the NCT e''_d = h'(e) h(e); on the line part that is
    beta^2 e = beta |e'|, on the curve part the deceleration (cn v + Fc)/M. The two meet
    with a jump at v_L (the NCT has a kink at e_L), so, like the paper's polygonal
    approximation, g = min(delta*v, (cn v + Fc)/M): the line of slope delta up to
    where it meets the deceleration line, then that line (continuous, monotonic).
    """
    m, cn, fc = mass_kg, viscous_n_s_per_m, coulomb_n
    beta = float(beta_1_per_s)
    k = force_constant_n_per_a / mass_kg
    # where the line v = beta s(v) meets the curve: bisection on v (beta s(v) - v changes sign)
    lo, hi = 1e-9, v_max_m_per_s
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if beta * _stopping_distance_m(mid, m, cn, fc) < mid:
            lo = mid
        else:
            hi = mid
    v_l = 0.5 * (lo + hi)
    e_l = v_l / beta
    # geometric spacing in v from v_L to v_max (dense where the curve bends most)
    ratio = (v_max_m_per_s / v_l) ** (1.0 / (points - 1))
    vs = [v_l * ratio**j for j in range(points - 1)] + [v_max_m_per_s]
    nct_e = [0.0, e_l] + [_stopping_distance_m(v, m, cn, fc) for v in vs[1:]]
    nct_de = [0.0, v_l] + vs[1:]
    delta = beta
    v1 = fc / (m * delta - cn)       # delta v = (cn v + Fc)/M
    g_end = (cn * v_max_m_per_s + fc) / m
    kp, ki = pi_gains(zeta, wn_rad_per_s, k)
    return NctfDesign(
        beta_1_per_s=beta,
        delta_1_per_s=delta,
        td_s=1.0 / (2.0 * beta),
        n=n,
        lambda_s=1.0 / (n * beta),
        zeta=zeta,
        wn_rad_per_s=wn_rad_per_s,
        gain_m_per_s2_per_a=k,
        kp_a_s_per_m=kp,
        ki_a_per_m=ki,
        nct_e_m=nct_e,
        nct_de_m_per_s=nct_de,
        delta_de_m_per_s=[0.0, v1, v_max_m_per_s],
        delta_dde_m_per_s2=[0.0, delta * v1, g_end],
        source="controller.laws.registry.paper_design(): analytic NCT from Table 1 (Coulomb + viscous)",
    )
