"""The NCTF design procedure of section 3.2 (steps I-IV), as functions of a recorded
open-loop experiment.

I   NCT: drive the mechanism open-loop with a designed current pulse, remove the input,
    and read the deceleration part as speed against remaining distance to the stopping
    point, h(s). Near the origin replace it by the line of slope beta (e_L where they
    meet). PI gains Kp = 2 zeta wn / K, Ki = wn^2 / K, with K identified from the
    same record (initial acceleration per ampere, eq. 1 fitted by least squares).
II  delta-block: the deceleration along the NCT, e''_delta = (d e'_NCT / d e) e'_NCT
    (eq. 2), approximated by a polygonal line, slope delta = beta near the origin.
III Td = 1/(2 beta).
IV  lambda = 1/(n beta).

Beyond the paper: the feedforward's friction model (controller.laws.feedforward) from the
same record, `identify_friction`: the end of the coast and the spring-back after the
stop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter

from controller.laws.design_data import NctfDesign, pi_gains, stopping_distance_m
from hal.errors import DesignError


@dataclass(frozen=True)
class PulsePlan:
    current_a: float        # pulse amplitude (sign gives the direction)
    duration_s: float       # pulse length; then zero input
    record_s: float         # total record length
    predicted_peak_speed_m_per_s: float
    predicted_travel_m: float  # signed displacement from the start, nominal model


def plan_pulse(*, mass_kg: float, force_constant_n_per_a: float, viscous_n_s_per_m: float, coulomb_n: float,
               peak_speed_m_per_s: float = 0.03, current_a: float = 2.0, start_m: float = 0.0,
               travel_limit_m: float = 20e-3, record_s: float | None = None) -> PulsePlan:
    """Design the open-loop pulse from nominal parameters (Table 1) so that the table
    reaches `peak_speed_m_per_s`, and predict where it stops. Raises DesignError if the
    predicted travel leaves +-travel_limit_m (with a 10 % margin on the prediction)."""
    m, kf, cn, fc = mass_kg, force_constant_n_per_a, viscous_n_s_per_m, coulomb_n
    drive_n = kf * abs(current_a) - fc
    if drive_n <= 0:
        raise DesignError(f"pulse current {current_a} A cannot overcome Coulomb friction {fc} N")
    v_inf = drive_n / cn if cn > 0 else math.inf
    if peak_speed_m_per_s >= v_inf:
        raise DesignError(f"peak speed {peak_speed_m_per_s} m/s unreachable with {current_a} A (terminal {v_inf:.3g} m/s)")
    tau = m / cn if cn > 0 else math.inf
    # eq. 1 with constant drive: v(t) = v_inf (1 - exp(-t/tau))
    t_p = -tau * math.log(1.0 - peak_speed_m_per_s / v_inf) if cn > 0 else peak_speed_m_per_s * m / drive_n
    s_acc = v_inf * (t_p - tau * (1.0 - math.exp(-t_p / tau))) if cn > 0 else 0.5 * peak_speed_m_per_s * t_p
    v0 = peak_speed_m_per_s
    # coasting with zero input: m v' = -cn v - fc, stopping distance and time
    if cn > 0 and fc > 0:
        s_dec = stopping_distance_m(v0, m, cn, fc)
        t_dec = (m / cn) * math.log1p(cn * v0 / fc)
    elif fc > 0:
        s_dec = m * v0 * v0 / (2 * fc)
        t_dec = m * v0 / fc
    else:
        raise DesignError("no friction: the table would not stop; give a Coulomb friction estimate")
    sign = 1.0 if current_a > 0 else -1.0
    travel = sign * (s_acc + s_dec)
    end = start_m + 1.1 * travel
    if abs(end) > travel_limit_m:
        raise DesignError(
            f"open-loop experiment refused: predicted stop at {1e3 * (start_m + travel):.2f} mm "
            f"(+10 % margin {1e3 * end:.2f} mm) leaves the travel range +-{1e3 * travel_limit_m:.1f} mm; "
            f"lower the peak speed, or start from the other side")
    rec = record_s if record_s is not None else t_p + 1.3 * t_dec + 0.2
    return PulsePlan(current_a=float(current_a), duration_s=t_p, record_s=rec,
                     predicted_peak_speed_m_per_s=v0, predicted_travel_m=travel)


@dataclass(frozen=True)
class Identified:
    gain_m_per_s2_per_a: float     # K = Kf/M
    alpha_1_per_s: float           # cn/M
    friction_m_per_s2: float       # Fc/M
    x_stop_m: float


def _savgol_window(dt_s: float, window_s: float = 0.01) -> int:
    """smooth_derivatives' velocity window in samples (odd, at least 7); its
    acceleration window is 2 w + 1, w either side of a sample."""
    return max(7, int(round(window_s / dt_s)) | 1)


def smooth_derivatives(t_s: np.ndarray, x_m: np.ndarray, window_s: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration by Savitzky-Golay differentiation of the quantised
    position (cubic, window ~window_s)."""
    dt = float(t_s[1] - t_s[0])
    w = _savgol_window(dt, window_s)
    v = savgol_filter(x_m, w, 3, deriv=1, delta=dt)
    a = savgol_filter(x_m, 2 * w + 1, 3, deriv=2, delta=dt)
    return v, a


#: filled-in runs up to this long are harmless to K: the worst place in the pulse of the
#: committed sim record changes K by 0.01 / 0.04 / 0.10 / 0.20 % for 1-4 samples, 0.54 /
#: 1.15 / 4.1 % for 6 / 8 / 12 (linear interpolation against a smooth trajectory)
SHORT_GAP_SAMPLES = 4


def near_unmeasured(measured: np.ndarray, half_width: int, short_gap: int = SHORT_GAP_SAMPLES) -> np.ndarray:
    """True where a sample lies within `half_width` samples of a run of more than
    `short_gap` samples that were not measured (skipped, stale or bridged: filled in by
    interpolation): a smoothed derivative there is partly the interpolation's."""
    gap = ~np.asarray(measured, dtype=bool)
    if not gap.any():
        return gap
    edges = np.flatnonzero(np.diff(np.concatenate([[0], gap.astype(np.int8), [0]])))
    long_gap = np.zeros(gap.size)
    for start, end in zip(edges[::2], edges[1::2]):
        if end - start > short_gap:
            long_gap[start:end] = 1.0
    if not long_gap.any():
        return np.zeros(gap.size, dtype=bool)
    return np.convolve(long_gap, np.ones(2 * half_width + 1), mode="same") > 0.0


def identify(t_s: np.ndarray, x_m: np.ndarray, i_applied_a: np.ndarray, *, guard_s: float = 0.01,
             v_min_m_per_s: float = 2e-3, measured: np.ndarray | None = None) -> Identified:
    """Fit eq. 1, a = K i - alpha v - f sign(v), by least squares over the sliding part
    of the record, away (guard_s) from the current switches and, given `measured`,
    from the samples that were filled in (their acceleration is the straight line of
    the interpolation: a 12-sample gap in every 300 took 3-5 % off K)."""
    v, a = smooth_derivatives(t_s, x_m)
    switch = np.flatnonzero(np.diff(i_applied_a) != 0.0)
    ok = np.abs(v) > v_min_m_per_s
    for j in switch:
        ok &= np.abs(t_s - t_s[j]) > guard_s
    ok[: int(guard_s / (t_s[1] - t_s[0]))] = False
    if measured is not None:
        # K rests on the few samples of the pulse away from its switches (16 of 2718 in
        # the committed sim design's record): a gap near them leaves none to fit K on
        pulse = int(np.count_nonzero(ok & (i_applied_a != 0.0)))
        ok &= ~near_unmeasured(measured, _savgol_window(float(t_s[1] - t_s[0])))   # the acceleration's reach
        left = int(np.count_nonzero(ok & (i_applied_a != 0.0)))
        if left < max(5, pulse // 2):
            raise DesignError(f"the open-loop record's pulse was not measured throughout: {pulse - left} of the "
                              f"{pulse} samples K is fitted on lie near a run of more than {SHORT_GAP_SAMPLES} "
                              f"filled-in ones (skipped ticks, stale or bridged positions: a device stall?); "
                              f"repeat the experiment")
    if ok.sum() < 20:
        raise DesignError("open-loop record too short or too slow to identify the plant gain")
    A = np.column_stack([i_applied_a[ok], -v[ok], -np.sign(v[ok])])
    (k, alpha, f), *_ = np.linalg.lstsq(A, a[ok], rcond=None)
    if not k > 0:
        raise DesignError(f"identified plant gain K = {k:.3g} is not positive: check the current sign and wiring")
    return Identified(float(k), float(alpha), float(f), float(x_m[-1]))


def measured_nct(t_s: np.ndarray, x_m: np.ndarray, i_applied_a: np.ndarray,
                 v_stop_m_per_s: float = 5e-6, guard_s: float = 0.015) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The deceleration part of the record: remaining distance s >= 0 to the stopping
    point, speed v >= 0 and deceleration d >= 0, ordered by s (design step I)."""
    v, a = smooth_derivatives(t_s, x_m)
    off = np.flatnonzero(i_applied_a != 0.0)
    if off.size == 0:
        raise DesignError("the open-loop record has no current pulse")
    dt = float(t_s[1] - t_s[0])
    j0 = int(off[-1]) + 1 + int(round(guard_s / dt))  # skip the smoothing transient of the switch-off
    sign = 1.0 if x_m[-1] >= x_m[0] else -1.0
    vs = sign * v[j0:]
    if vs.size == 0 or vs.max() <= v_stop_m_per_s:
        raise DesignError("the table did not move in the open-loop experiment")
    peak = int(np.argmax(vs))
    below = np.flatnonzero(vs[peak:] < v_stop_m_per_s)
    if below.size == 0 or vs.size - (peak + int(below[0])) < 10:
        raise DesignError("the table had not stopped by the end of the open-loop record; lengthen it")
    j1 = peak + int(below[0])
    x_stop = float(np.median(x_m[j0 + j1:]))
    s = sign * (x_stop - x_m[j0:j0 + j1 + 1])
    speed = vs[: j1 + 1]
    decel = -sign * a[j0:j0 + j1 + 1]
    order = np.argsort(s)
    s, speed, decel = s[order], speed[order], decel[order]
    keep = s > 0
    return s[keep], speed[keep], decel[keep]


def build_nct(s_m: np.ndarray, v_m_per_s: np.ndarray, beta_1_per_s: float, n_points: int = 40) -> tuple[list[float], list[float], float]:
    """Tabulate h(s): the measured curve made monotonic, on a geometric grid, with the
    line beta*s from the origin to e_L where it meets the curve."""
    v_mono = np.maximum.accumulate(v_m_per_s)
    s_max = float(s_m[-1])
    # e_L: first s where the line beta*s reaches the measured curve
    cross = np.flatnonzero(beta_1_per_s * s_m >= v_mono)
    if cross.size == 0:
        raise DesignError(f"the line of slope beta = {beta_1_per_s} 1/s never meets the measured NCT; lower beta")
    j = int(cross[0])
    if j == 0:
        e_l = float(s_m[0])
    else:  # interpolate the crossing between samples j-1 and j
        s0, s1 = s_m[j - 1], s_m[j]
        d0 = beta_1_per_s * s0 - v_mono[j - 1]
        d1 = beta_1_per_s * s1 - v_mono[j]
        e_l = float(s0 + (s1 - s0) * (-d0) / (d1 - d0)) if d1 != d0 else float(s1)
    grid = np.geomspace(e_l, s_max, n_points)
    h = np.interp(grid, s_m, v_mono)
    h[0] = beta_1_per_s * e_l
    h = np.maximum.accumulate(h)
    xs = [0.0] + [float(g) for g in grid]
    ys = [0.0] + [float(y) for y in h]
    # strictly increasing xs (geomspace is), ys non-decreasing
    return xs, ys, e_l


def build_delta_block(nct_e_m: list[float], nct_de_m_per_s: list[float], delta_1_per_s: float,
                      speed_m_per_s: np.ndarray, decel_m_per_s2: np.ndarray, n_segments: int = 6) -> tuple[list[float], list[float]]:
    """Polygonal delta-block (eq. 2): slope delta up to the NCT's line end v_L, then the
    measured deceleration along the NCT, averaged in `n_segments` speed bins."""
    v_l = nct_de_m_per_s[1]
    v_max = nct_de_m_per_s[-1]
    xs = [0.0, v_l]
    ys = [0.0, delta_1_per_s * v_l]
    edges = np.geomspace(max(2 * v_l, 1e-6), v_max, n_segments + 1)
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (speed_m_per_s >= lo) & (speed_m_per_s < hi)
        if sel.sum() < 5:
            continue
        xs.append(float(np.median(speed_m_per_s[sel])))
        ys.append(float(max(0.0, np.median(decel_m_per_s2[sel]))))
    return xs, ys


def repair_glitches(t_s: np.ndarray, x_m: np.ndarray, accel_limit_m_per_s2: float = 20.0,
                    max_fraction: float = 0.05) -> tuple[np.ndarray, int]:
    """Find the samples of a record that no motion of the stage can produce and bridge
    them by linear interpolation. A device stall shows as a held position (the driver
    returns the last good sample) followed by a jump; both give a second difference far
    beyond the largest acceleration the amplifier can cause (Kf I_max / M ~ 3.5 m/s^2;
    one interferometer count is 0.008 m/s^2 at 400 us). The held stretch before a jump
    is bridged too. Returns the repaired copy and the mask of the samples bridged; raises
    DesignError when more than `max_fraction` of the record had to be bridged."""
    x = np.array(x_m, dtype=float)
    n = x.size
    dt = float(t_s[1] - t_s[0])
    acc = np.abs(np.diff(x, 2)) / (dt * dt)
    bad = np.zeros(n, dtype=bool)
    for j in np.flatnonzero(acc > accel_limit_m_per_s2) + 1:   # sample j is the middle one
        bad[j] = True
        if j + 1 < n:
            bad[j + 1] = True
        k = j - 1
        while k > 0 and x[k] == x[k - 1] and x[k] != x[j + 1 if j + 1 < n else j]:
            bad[k] = True                                        # held while the table moved
            k -= 1
    n_bad = int(bad.sum())
    if n_bad > max_fraction * n:
        raise DesignError(f"the open-loop record has {n_bad} of {n} samples that no motion can produce "
                          f"(held or jumping positions: a device stall?); repeat the experiment")
    if n_bad:
        good = ~bad
        x[bad] = np.interp(np.flatnonzero(bad), np.flatnonzero(good), x[good])
    return x, bad


def design_from_record(t_s: np.ndarray, x_m: np.ndarray, i_applied_a: np.ndarray, *, beta_1_per_s: float = 110.0,
                       n: int = 3, zeta: float = 0.565, wn_rad_per_s: float = 45.74, source: str = "",
                       measured: np.ndarray | None = None) -> tuple[NctfDesign, dict]:
    """Steps I-IV from one open-loop record. `measured` (optional): False where the
    record's sample was filled in (a skipped tick, a stale position); K is fitted away
    from those and from the samples repair_glitches bridges. Returns the design and the
    intermediate data (for the figure and the report)."""
    x_m, bridged = repair_glitches(t_s, x_m)
    n_bridged = int(bridged.sum())
    if measured is not None or n_bridged:
        measured = (np.ones(x_m.size, dtype=bool) if measured is None else np.asarray(measured, dtype=bool)) & ~bridged
    ident = identify(t_s, x_m, i_applied_a, measured=measured)
    s, speed, decel = measured_nct(t_s, x_m, i_applied_a)
    nct_e, nct_de, e_l = build_nct(s, speed, beta_1_per_s)
    delta = beta_1_per_s  # section 3.2 II: same inclination as the NCT
    d_de, d_dde = build_delta_block(nct_e, nct_de, delta, speed, decel)
    k = ident.gain_m_per_s2_per_a
    kp, ki = pi_gains(zeta, wn_rad_per_s, k)
    design = NctfDesign(
        beta_1_per_s=beta_1_per_s, delta_1_per_s=delta, td_s=1.0 / (2.0 * beta_1_per_s), n=n,
        lambda_s=1.0 / (n * beta_1_per_s), zeta=zeta, wn_rad_per_s=wn_rad_per_s, gain_m_per_s2_per_a=k,
        kp_a_s_per_m=kp, ki_a_per_m=ki,
        nct_e_m=nct_e, nct_de_m_per_s=nct_de, delta_de_m_per_s=d_de, delta_dde_m_per_s2=d_dde, source=source)
    info = {"identified": ident, "e_l_m": e_l, "s_m": s, "speed_m_per_s": speed, "decel_m_per_s2": decel,
            "bridged_samples": n_bridged}
    fit = identify_friction(t_s, x_m, i_applied_a, ident)
    info["friction"] = fit
    info["feedforward"] = feedforward_design(ident, fit)
    return design, info


def feedforward_design(ident: Identified, fit: FrictionFit, lead_periods: float = 1.5):
    """The [feedforward] table: K and alpha of `identify` (the K of the NCTF gains) and
    the friction of `identify_friction`, all from the one open-loop record."""
    from controller.laws.feedforward import FeedforwardDesign
    return FeedforwardDesign(
        gain_m_per_s2_per_a=ident.gain_m_per_s2_per_a, alpha_1_per_s=max(0.0, ident.alpha_1_per_s),
        coulomb_m_per_s2=fit.coulomb_m_per_s2, static_m_per_s2=fit.static_m_per_s2,
        stribeck_velocity_m_per_s=fit.stribeck_velocity_m_per_s,
        presliding_stiffness_1_per_s2=fit.presliding_stiffness_1_per_s2,
        presliding_damping_1_per_s=fit.presliding_damping_1_per_s, lead_periods=lead_periods,
        source=(f"identify(): sliding part away from the switches (K, alpha, Coulomb); identify_friction(): "
                f"record {fit.t_start_s:.4f}-{fit.t_end_s:.4f} s (coast below 4 mm/s, stop at {fit.t_stop_s:.4f} s, "
                f"spring-back {fit.springback_m * 1e6:.2f} um), rms residual {fit.rms_residual_m * 1e9:.2f} nm"))


# -- beyond the paper: the friction model of the feedforward, from the same record ---------
@dataclass(frozen=True)
class FrictionFit:
    """LuGre friction per unit mass identified from the stop of the open-loop record."""
    coulomb_m_per_s2: float          # fc = Fc/M (from `identify`, the sliding part)
    static_m_per_s2: float           # fs = Fs/M
    stribeck_velocity_m_per_s: float  # vs
    presliding_stiffness_1_per_s2: float  # k0 = sigma0/M
    presliding_damping_1_per_s: float     # d1 = sigma1/M
    t_start_s: float                 # the fitted part of the record: from here ...
    t_end_s: float                   # ... to here
    t_stop_s: float                  # where the table stopped
    springback_m: float              # measured travel back after the stop
    rms_residual_m: float            # fit quality


def simulate_coast(t_s: np.ndarray, x0_m: float, v0_m_per_s: float, alpha_1_per_s: float, fc: float, fs: float,
                   vs: float, k0: float, d1: float, substeps: int = 4) -> np.ndarray:
    """Zero-input motion x'' = -alpha x' - (k0 z + d1 z') with the LuGre bristle
    z' = x' - k0 |x'| z / g(x'), g = fc + (fs - fc) exp(-(x'/vs)^2), from sliding at v0 in
    steady state; positions at the times t_s (uniform). The plant's integration scheme
    (exact bristle step for constant v, then v; sim_backend/plant.py) in per-mass units."""
    dt = float(t_s[1] - t_s[0])
    h = dt / substeps
    exp = math.exp
    x, v = float(x0_m), float(v0_m_per_s)
    g0 = fc + (fs - fc) * exp(-(v / vs) ** 2)
    z = math.copysign(g0 / k0, v) if v != 0.0 else 0.0
    out = np.empty(t_s.size)
    for k in range(t_s.size):
        out[k] = x
        for _ in range(substeps):
            if v != 0.0:
                w2 = (v / vs) ** 2
                g = fc + (fs - fc) * exp(-w2) if w2 < 40.0 else fc
                zs = g / k0 if v > 0.0 else -g / k0
                zn = zs + (z - zs) * exp(-k0 * abs(v) * h / g)
                f = k0 * zn + d1 * (zn - z) / h
                z = zn
            else:
                f = k0 * z
            vn = v + (-alpha_1_per_s * v - f) * h
            x += 0.5 * (v + vn) * h
            v = vn
    return out


def identify_friction(t_s: np.ndarray, x_m: np.ndarray, i_applied_a: np.ndarray, ident: Identified, *,
                      v_start_m_per_s: float = 4e-3, after_stop_s: float = 0.25) -> FrictionFit:
    """The friction near zero speed, from the end of the coast of the open-loop record
    (input off): the last part of the deceleration, from `v_start` down to the stop,
    where friction rises from the Coulomb level towards the static level (Stribeck), and
    the `after_stop_s` after it, where the deflected contact springs the table back and
    rings (pre-sliding stiffness and damping; the ring's frequency is sqrt(k0)). A
    least-squares fit of the measured position by `simulate_coast` with K, alpha and the
    Coulomb level fc fixed by `identify` (the sliding part), free: fs, vs, k0, d1 and
    the speed at the start of the fitted part. Raises DesignError if the record has no
    such part (the table did not stop inside it)."""
    from scipy.optimize import least_squares

    v, _ = smooth_derivatives(t_s, x_m)
    off = np.flatnonzero(i_applied_a != 0.0)
    if off.size == 0:
        raise DesignError("the open-loop record has no current pulse")
    dt = float(t_s[1] - t_s[0])
    sign = 1.0 if x_m[-1] >= x_m[0] else -1.0
    xs, vs_ = sign * (x_m - x_m[0]), sign * v
    j_off = int(off[-1]) + 1
    j_peak = j_off + int(np.argmax(vs_[j_off:]))
    j_stop = j_peak + int(np.argmax(xs[j_peak:]))           # the furthest point: speed 0
    slow = np.flatnonzero(vs_[j_peak:j_stop] > v_start_m_per_s)
    if slow.size == 0 or j_stop >= xs.size - 10:
        raise DesignError("the open-loop record has no coast down to a stop to identify the friction near zero speed")
    j0 = j_peak + int(slow[-1]) + 1                          # speed falls below v_start here
    j1 = min(xs.size, j_stop + int(round(after_stop_s / dt)))
    if j1 - j_stop < int(0.1 / dt):
        raise DesignError("the open-loop record ends too soon after the stop to identify the pre-sliding; lengthen it")
    tt, xx = t_s[j0:j1] - t_s[j0], xs[j0:j1]
    fc = abs(ident.friction_m_per_s2)
    alpha = ident.alpha_1_per_s
    back = float(xs[j_stop] - np.median(xs[j1 - int(0.05 / dt):j1]))
    k0_guess = 1.2 * fc / max(back, 1e-7)

    def model(p: np.ndarray) -> np.ndarray:
        fs, vs, k0, d1 = fc * (1.0 + math.exp(p[0])), math.exp(p[1]), math.exp(p[2]), math.exp(p[3])
        return simulate_coast(tt, float(xx[0]), float(p[4]), alpha, fc, fs, vs, k0, d1)

    p0 = np.array([math.log(0.2), math.log(1e-3), math.log(k0_guess), math.log(0.3 * math.sqrt(k0_guess)),
                   float(vs_[j0])])
    sol = least_squares(lambda p: (model(p) - xx) * 1e6, p0, x_scale=np.array([1.0, 1.0, 1.0, 1.0, 1e-3]),
                        diff_step=1e-4, max_nfev=400)
    p = sol.x
    res = model(p) - xx
    return FrictionFit(coulomb_m_per_s2=fc, static_m_per_s2=fc * (1.0 + math.exp(p[0])),
                       stribeck_velocity_m_per_s=math.exp(p[1]), presliding_stiffness_1_per_s2=math.exp(p[2]),
                       presliding_damping_1_per_s=math.exp(p[3]), t_start_s=float(t_s[j0]),
                       t_end_s=float(t_s[j1 - 1]), t_stop_s=float(t_s[j_stop]), springback_m=back,
                       rms_residual_m=float(np.sqrt(np.mean(res * res))))
