"""Linear analysis of the control loops in discrete time (eq. 3, sections 3.3-3.4).

NCTF (CM: lambda = 0):  T(z) = z^-1 Gn Gc Gp / (1 + z^-1 Gn Gc Gp)
    Gn(z) = (beta + D) + D (delta + D) lambda,  D(z) = (z-1)/((T+Td) z - Td)
    Gc(z) = Kp + Ki T z/(z-1)
    Gp(z) = (Kfm/alpha^2) [(aT - 1 + e^-aT) z + (1 - e^-aT - aT e^-aT)] / ((z-1)(z-e^-aT))
            (ZOH of Kfm/(s(s+alpha)); the seed's Gp lost the alpha factors)
PDDO: the PD law with the Tustin DOB of controller.laws.pddo, same plant and delay.
The disturbance force enters at the plant input: X/F = (Gp/Kf) / (1 + L).
Polynomials are numpy arrays in descending powers of z; transfer functions are
python-control objects with dt = T.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace

import control
import numpy as np

from controller.laws.design_data import NctfDesign
from controller.laws.filters import tustin_lowpass2, tustin_lowpass2_s2
from controller.laws.pddo import PddoParams
from sim_backend.params import CONDITIONS as STAGE_CONDITIONS

PERIOD_S = 400e-6


@dataclass(frozen=True)
class PlantModel:
    """Linear part of eq. 1 (Table 1 defaults)."""

    mass_kg: float = 10.5
    force_constant_n_per_a: float = 6.12
    viscous_n_s_per_m: float = 9.3

    @property
    def kfm(self) -> float:
        return self.force_constant_n_per_a / self.mass_kg

    @property
    def alpha_1_per_s(self) -> float:
        return self.viscous_n_s_per_m / self.mass_kg

    def with_mass_scale(self, scale: float) -> "PlantModel":
        return replace(self, mass_kg=self.mass_kg * scale)

    def with_viscous_scale(self, scale: float) -> "PlantModel":
        return replace(self, viscous_n_s_per_m=self.viscous_n_s_per_m * scale)


NOMINAL = PlantModel()

#: the linear part of section 4's conditions (sim_backend.params.CONDITIONS): Coulomb
#: friction is not in the linear model, so friction x4 / viscous x2 is viscous x2 here
def _linear_condition(scales: dict[str, float]) -> PlantModel:
    unknown = set(scales) - {"mass_scale", "viscous_scale", "coulomb_scale"}
    if unknown:
        raise ValueError(f"condition scales {sorted(unknown)} have no linear counterpart here")
    return NOMINAL.with_mass_scale(scales.get("mass_scale", 1.0)).with_viscous_scale(scales.get("viscous_scale", 1.0))


CONDITION_PLANTS: dict[str, PlantModel] = {name: _linear_condition(s) for name, s in STAGE_CONDITIONS.items()}


# -- building blocks -----------------------------------------------------------------

def zoh_plant(kfm: float, alpha: float, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Gp(z), ZOH of Kfm/(s(s+alpha)) (eq. 3 with the alpha factors restored)."""
    at = alpha * period_s
    if at < 1e-6:  # alpha -> 0: ZOH of Kfm/s^2
        num = kfm * period_s**2 / 2.0 * np.array([1.0, 1.0])
    else:
        ea = math.exp(-at)
        num = kfm / alpha**2 * np.array([at - 1.0 + ea, 1.0 - ea - at * ea])
    den = np.polymul([1.0, -1.0], [1.0, -math.exp(-at)])
    return num, den


def derivative_filter(period_s: float, td_s: float) -> tuple[np.ndarray, np.ndarray]:
    """D(z) = (z-1)/((T+Td) z - Td)."""
    return np.array([1.0, -1.0]), np.array([period_s + td_s, -td_s])


def nct_block(beta: float, delta: float, lam: float, period_s: float, td_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Gn(z) = beta + D + lambda D (delta + D), over the common denominator dd^2."""
    dn, dd = derivative_filter(period_s, td_s)
    num = np.polyadd(np.polyadd(beta * np.polymul(dd, dd), np.polymul(dn, dd)),
                     lam * np.polymul(dn, np.polyadd(delta * dd, dn)))
    return num, np.polymul(dd, dd)


def pi_block(kp: float, ki: float, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Gc(z) = Kp + Ki T z/(z-1) = ((Kp + Ki T) z - Kp)/(z - 1)."""
    return np.array([kp + ki * period_s, -kp]), np.array([1.0, -1.0])


def damping(poles: np.ndarray, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(wn [rad/s], zeta) of discrete poles via s = ln(z)/T. A pole at z = 0 counts as
    infinitely fast and fully damped."""
    poles = np.atleast_1d(np.asarray(poles, dtype=complex))
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.log(poles) / period_s
        wn = np.abs(s)
        zeta = np.where(np.abs(poles) < 1e-12, 1.0, -s.real / wn)
    return wn, zeta


@dataclass
class LoopAnalysis:
    """A linearised loop: open loop L(z) broken at the plant input, xr->x closed loop,
    force->x disturbance response [m/N], poles and margins."""

    name: str
    period_s: float
    open_loop: control.TransferFunction
    closed_loop: control.TransferFunction
    disturbance: control.TransferFunction
    char_poly: np.ndarray

    @property
    def poles(self) -> np.ndarray:
        return np.roots(self.char_poly)

    @property
    def max_abs_pole(self) -> float:
        return float(np.max(np.abs(self.poles)))

    @property
    def stable(self) -> bool:
        return self.max_abs_pole < 1.0

    @property
    def min_damping(self) -> float:
        return float(np.min(damping(self.poles, self.period_s)[1]))

    def margins(self) -> tuple[float, float, float]:
        """(gain margin [dB], phase margin [deg], vector margin = min |1 + L|)."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            gm, pm, sm, *_ = control.stability_margins(self.open_loop)
        gm_db = 20.0 * math.log10(gm) if gm and np.isfinite(gm) and gm > 0 else float("inf")
        return gm_db, float(pm), float(sm)

    def bandwidth_rad_per_s(self) -> float:
        """-3 dB bandwidth of T(z): the lowest w at which |T(e^jwT)| falls below
        |T(1)|/sqrt(2) (after any resonance peak). nan for an unstable loop or one that
        never falls below it before Nyquist."""
        if not self.stable:
            return float("nan")
        num, den = _tf_polys(self.closed_loop)
        mag = lambda w: abs(np.polyval(num, np.exp(1j * w * self.period_s)) /  # noqa: E731
                            np.polyval(den, np.exp(1j * w * self.period_s)))
        level = mag(0.0) / math.sqrt(2.0)
        w = np.geomspace(1e-2, math.pi / self.period_s, 4000)
        below = np.nonzero(np.array([mag(x) for x in w]) < level)[0]
        if below.size == 0 or below[0] == 0:
            return float("nan")
        lo, hi = w[below[0] - 1], w[below[0]]
        for _ in range(60):                      # bisection on the crossing
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if mag(mid) >= level else (lo, mid)
        return 0.5 * (lo + hi)

    def peak_gain(self) -> tuple[float, float]:
        """(max |T(e^jwT)| / |T(1)|, the w [rad/s] where it is) up to Nyquist: the
        resonance of the reference response (nan for an unstable loop)."""
        if not self.stable:
            return float("nan"), float("nan")
        num, den = _tf_polys(self.closed_loop)
        w = np.geomspace(1e-2, math.pi / self.period_s, 4000)
        z = np.exp(1j * w * self.period_s)
        mag = np.abs(np.polyval(num, z) / np.polyval(den, z)) / abs(np.polyval(num, 1.0) / np.polyval(den, 1.0))
        k = int(np.argmax(mag))
        return float(mag[k]), float(w[k])

    def disturbance_magnitude(self, w_rad_per_s: np.ndarray) -> np.ndarray:
        """|X/F|(e^{jwT}) [m/N]."""
        z = np.exp(1j * np.asarray(w_rad_per_s) * self.period_s)
        num, den = _tf_polys(self.disturbance)
        return np.abs(np.polyval(num, z) / np.polyval(den, z))


def _tf_polys(tf: control.TransferFunction) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(tf.num[0][0], float), np.asarray(tf.den[0][0], float)


def _loop(name: str, num_l: np.ndarray, den_l: np.ndarray, num_cl: np.ndarray,
          num_dist: np.ndarray, period_s: float) -> LoopAnalysis:
    ch = np.polyadd(den_l, num_l)
    return LoopAnalysis(
        name=name,
        period_s=period_s,
        open_loop=control.tf(num_l, den_l, period_s),
        closed_loop=control.tf(num_cl, ch, period_s),
        disturbance=control.tf(num_dist, ch, period_s),
        char_poly=ch,
    )


# -- NCTF ------------------------------------------------------------------------------

def nctf_loop(*, beta: float, delta: float, lam: float, td_s: float, kp: float, ki: float,
              kfm: float, alpha: float, period_s: float = PERIOD_S, force_constant_n_per_a: float = 6.12,
              name: str = "nctf") -> LoopAnalysis:
    """Eq. 3. lam = 0 is CM NCTF. kp [A s/m], ki [A/m] act on u_p [m/s]; kfm, alpha are
    the *plant's* (they may differ from the K the gains were designed with)."""
    gnn, gnd = nct_block(beta, delta, lam, period_s, td_s)
    gcn, gcd = pi_block(kp, ki, period_s)
    pn, pd = zoh_plant(kfm, alpha, period_s)
    num_l = np.polymul(np.polymul(gnn, gcn), pn)
    den_l = np.polymul(np.polymul(np.polymul(gnd, gcd), pd), [1.0, 0.0])       # z^-1 delay
    # X/F = (Gp/Kf)/(1+L) = pn * z gnd gcd / (Kf * ch)  (pd cancels exactly)
    num_dist = np.polymul(pn, np.polymul(np.polymul(gnd, gcd), [1.0, 0.0])) / force_constant_n_per_a
    return _loop(name, num_l, den_l, num_l, num_dist, period_s)


def nctf_loop_from_design(design: NctfDesign, accel_reference: bool, plant: PlantModel = NOMINAL,
                          period_s: float = PERIOD_S, n: int | None = None) -> LoopAnalysis:
    """The linearised CM (accel_reference=False) or AR-CM loop of a design file; with
    `n`, AR-CM uses lambda = 1/(n beta) instead of the design's lambda."""
    lam = 0.0
    if accel_reference:
        lam = design.lambda_s if n is None else 1.0 / (n * design.beta_1_per_s)
    return nctf_loop(
        beta=design.beta_1_per_s, delta=design.delta_1_per_s,
        lam=lam, td_s=design.td_s,
        kp=design.kp_a_s_per_m, ki=design.ki_a_per_m,
        kfm=plant.kfm, alpha=plant.alpha_1_per_s, period_s=period_s,
        force_constant_n_per_a=plant.force_constant_n_per_a,
        name="ar-cm" if accel_reference else "cm",
    )


def stability_chart(beta_t: float, n: int, zetas: np.ndarray, wn_ts: np.ndarray,
                    alpha_t: float = NOMINAL.alpha_1_per_s * PERIOD_S) -> np.ndarray:
    """Boolean grid [len(zetas), len(wn_ts)]: True where every pole of eq. 3 lies inside
    the unit circle (see pole_radius_chart)."""
    return pole_radius_chart(beta_t, n, zetas, wn_ts, alpha_t) < 1.0


def pole_radius_chart(beta_t: float, n: int, zetas: np.ndarray, wn_ts: np.ndarray,
                      alpha_t: float = NOMINAL.alpha_1_per_s * PERIOD_S) -> np.ndarray:
    """Largest pole magnitude of eq. 3 on a grid [len(zetas), len(wn_ts)], with
    delta = beta, Td = 1/(2 beta), lambda beta = 1/n (n = 0: CM) and Kp = 2 zeta wn/K,
    Ki = wn^2/K designed with the plant's K (so K cancels).

    The characteristic polynomial is linear in (Kp, Ki T): den_L + Kp A1 + Ki T A2, so
    the grid is one stacked companion-matrix eigenvalue problem."""
    t = PERIOD_S
    beta = beta_t / t
    lam = 0.0 if n == 0 else 1.0 / (n * beta)
    gnn, gnd = nct_block(beta, beta, lam, t, 1.0 / (2.0 * beta))
    pn, pd = zoh_plant(1.0, alpha_t / t, t)                       # Kfm = 1: K cancels
    den_l = np.polymul(np.polymul(np.polymul(gnd, [1.0, -1.0]), pd), [1.0, 0.0])
    a1 = np.polymul(np.polymul(gnn, [1.0, -1.0]), pn)
    a2 = np.polymul(np.polymul(gnn, [1.0, 0.0]), pn)
    deg = len(den_l) - 1
    a1 = np.concatenate([np.zeros(deg + 1 - len(a1)), a1])
    a2 = np.concatenate([np.zeros(deg + 1 - len(a2)), a2])
    zg, wg = np.meshgrid(np.asarray(zetas, float), np.asarray(wn_ts, float), indexing="ij")
    kp = 2.0 * zg * wg / t              # Kp K
    kit = wg**2 / t                      # Ki K T
    coeffs = den_l[None, None, :] + kp[..., None] * a1 + kit[..., None] * a2
    c = coeffs.reshape(-1, deg + 1)
    c = c / c[:, :1]
    comp = np.zeros((c.shape[0], deg, deg))
    comp[:, 0, :] = -c[:, 1:]
    comp[:, np.arange(1, deg), np.arange(deg - 1)] = 1.0
    rho = np.max(np.abs(np.linalg.eigvals(comp)), axis=1)
    return rho.reshape(zg.shape)


# -- PDDO ------------------------------------------------------------------------------

def pddo_loop(params: PddoParams, plant: PlantModel = NOMINAL, period_s: float = PERIOD_S,
              name: str = "pddo") -> LoopAnalysis:
    """PD + DOB exactly as controller.laws.pddo computes it:
        i = C e - d_hat,  d_hat = (Mn/Kfn) Qx x - Qi z^-1 i,  x = z^-1 Gp i (+ Gp F/Kf)
    so  L = (C + (Mn/Kfn) Qx) z^-1 Gp / (1 - z^-1 Qi)."""
    dn, dd = derivative_filter(period_s, params.td_s)
    cn = np.polyadd(params.kp_a_per_m * dd, params.kd_a_s_per_m * dn)     # C = Kp + Kd D
    cd = dd
    qi = tustin_lowpass2(params.observer_bandwidth_rad_per_s, params.observer_damping, period_s)
    qx = tustin_lowpass2_s2(params.observer_bandwidth_rad_per_s, params.observer_damping, period_s)
    qin, qd = (np.array(v) for v in qi.coefficients())
    qxn, qxd = (np.array(v) for v in qx.coefficients())
    assert np.allclose(qd, qxd)
    m = params.nominal_mass_kg / params.nominal_force_constant_n_per_a
    pn, pd = zoh_plant(plant.kfm, plant.alpha_1_per_s, period_s)
    zq_minus_qi = np.polyadd(np.polymul([1.0, 0.0], qd), -qin)              # z qd - qin
    num_l = np.polymul(np.polyadd(np.polymul(cn, qd), m * np.polymul(qxn, cd)), pn)
    den_l = np.polymul(np.polymul(cd, pd), zq_minus_qi)
    num_cl = np.polymul(np.polymul(cn, qd), pn)
    num_dist = np.polymul(pn, np.polymul(cd, zq_minus_qi)) / plant.force_constant_n_per_a
    return _loop(name, num_l, den_l, num_cl, num_dist, period_s)


def pd_loop(params: PddoParams, plant: PlantModel = NOMINAL, period_s: float = PERIOD_S) -> LoopAnalysis:
    """The PD loop alone (no DOB), for comparison with the design wn / zeta."""
    dn, dd = derivative_filter(period_s, params.td_s)
    cn = np.polyadd(params.kp_a_per_m * dd, params.kd_a_s_per_m * dn)
    pn, pd = zoh_plant(plant.kfm, plant.alpha_1_per_s, period_s)
    num_l = np.polymul(cn, pn)
    den_l = np.polymul(np.polymul(dd, pd), [1.0, 0.0])
    num_dist = np.polymul(pn, np.polymul(dd, [1.0, 0.0])) / plant.force_constant_n_per_a
    return _loop("pd", num_l, den_l, num_l, num_dist, period_s)


def pole_table(loop: LoopAnalysis) -> list[tuple[complex, float, float]]:
    """[(z, wn rad/s, zeta)] sorted by wn."""
    p = loop.poles
    wn, z = damping(p, loop.period_s)
    rows = sorted(zip(p, wn, z), key=lambda r: (r[1], r[0].imag))
    return [(complex(a), float(b), float(c)) for a, b, c in rows]
