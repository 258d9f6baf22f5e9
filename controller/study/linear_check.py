"""Where the linear analysis of eq. 3 and the nonlinear simulation must agree: near the
origin, with friction switched off, a loop's dominant pole pair z = exp((sigma +- j w) T)
sets how the error rings down (sigma < 0) or grows (sigma > 0) after a step. This
module measures (sigma, w) from a simulated trace and runs the comparison runs.
"""

from __future__ import annotations

import cmath
import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from controller.laws.design_data import NctfDesign
from controller.study.analysis import LoopAnalysis
from controller.study.experiments import Input, simulate
from controller.study.metrics import step_metrics
from sim_backend.params import StageParams


@dataclass(frozen=True)
class Oscillation:
    """A damped (sigma < 0) or growing (sigma > 0) oscillation e ~ exp(sigma t) cos(w t)."""

    sigma_1_per_s: float
    omega_rad_per_s: float
    n_peaks: int = 0                   # half-cycles used (measured only)
    amplitude_m: float = float("nan")  # largest peak used (measured only)

    @property
    def zeta(self) -> float:
        """Damping ratio of the pair: -sigma / |s|."""
        return -self.sigma_1_per_s / math.hypot(self.sigma_1_per_s, self.omega_rad_per_s)


def dominant_pair(loop: LoopAnalysis, max_zeta: float = 0.99) -> Oscillation | None:
    """The oscillatory pole pair (zeta < max_zeta) of largest |z|, as s = ln(z)/T; None
    if there is none (a near-double real pole split by rounding does not count)."""
    pairs = [Oscillation(s.real, abs(s.imag)) for z in loop.poles if z.imag > 0.0
             for s in (cmath.log(z) / loop.period_s,)]
    pairs = [p for p in pairs if p.zeta < max_zeta]
    if not pairs:
        return None
    return max(pairs, key=lambda p: p.sigma_1_per_s)


def half_cycle_peaks(t_s: np.ndarray, e_m: np.ndarray, floor_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(times, |e| peaks) of the half-cycles of e: the signal split at its sign changes,
    the largest |e| of each lobe. Lobes below `floor_m` (quantisation, noise) are
    dropped, and so are the first and last (cut by the window)."""
    s = np.sign(e_m)
    s[np.abs(e_m) < floor_m] = 0.0
    idx = np.flatnonzero(s != 0.0)
    if idx.size == 0:
        return np.empty(0), np.empty(0)
    signs = s[idx]
    breaks = np.flatnonzero(np.diff(signs) != 0.0) + 1
    times, peaks = [], []
    for lobe in np.split(idx, breaks)[1:-1]:
        k = lobe[np.argmax(np.abs(e_m[lobe]))]
        times.append(t_s[k])
        peaks.append(abs(e_m[k]))
    return np.asarray(times), np.asarray(peaks)


def measure_oscillation(t_s: np.ndarray, e_m: np.ndarray, t_from_s: float, t_to_s: float = math.inf,
                        floor_m: float = 20e-9, ceiling_m: float = math.inf,
                        min_peaks: int = 4) -> Oscillation | None:
    """Fit ln|peak| = a + sigma t over the half-cycle peaks in [t_from, t_to] whose size
    is in [floor, ceiling] (ceiling: the linear range of the NCT); w = pi / the median
    half-cycle spacing. None if fewer than `min_peaks` half-cycles qualify."""
    m = (t_s >= t_from_s) & (t_s <= t_to_s)
    tp, pk = half_cycle_peaks(t_s[m], e_m[m], floor_m)
    keep = pk <= ceiling_m                 # inside the linear range only
    tp, pk = tp[keep], pk[keep]
    if tp.size < min_peaks:
        return None
    sigma, _ = np.polyfit(tp, np.log(pk), 1)
    omega = math.pi / float(np.median(np.diff(tp)))
    return Oscillation(float(sigma), omega, int(tp.size), float(pk.max()))


def frictionless(params: StageParams) -> StageParams:
    """The stage with Coulomb, static and pre-sliding friction switched off (viscous
    damping kept: it is the alpha of eq. 3's plant)."""
    return dataclasses.replace(params, coulomb_scale=0.0)


def overshoot_pct(trace: dict[str, np.ndarray], height_m: float) -> float:
    """Overshoot [%] of a step trace from 0 (controller/study/metrics.py's definition)."""
    return step_metrics(trace["t"], trace["xr"], trace["x"], 0.0, 0.0, height_m)["os_pct"]


def step_trace(controller: str, params: StageParams, design: NctfDesign, pddo: dict, height_m: float,
               record_s: float, n: int | None = None) -> dict[str, np.ndarray]:
    """A noise-free step run (the interferometer's quantisation only)."""
    params = dataclasses.replace(params, sensor_noise_m=0.0)
    return simulate(controller, params, design if n is None else design.with_n(n), pddo,
                    Input("check", "step", height_m=height_m, record_s=record_s))


def settle_window_start(t_s: np.ndarray, e_m: np.ndarray, linear_range_m: float, after_s: float = 0.05) -> float:
    """The first time |e| is inside the NCT's linear range, plus `after_s` for the fast
    modes to die out."""
    inside = np.flatnonzero(np.abs(e_m) < linear_range_m)
    return (float(t_s[inside[0]]) if inside.size else float(t_s[-1])) + after_s
