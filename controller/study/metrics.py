"""Performance indexes of section 4, computed from recorded traces (SI in, SI out).

Step input (positioning):
- tr: rise time, 10 % to 90 % of the step height (the paper does not define it).
- os: overshoot in % of the step, (max signed excursion past the target)/step*100, 0 if
  the table never passes the target.
- ts: positioning time, from the step to the first instant after which |e| stays below
  the band (100 nm) until the end of the record; the record length if it never does.
- accuracy: the residual |e| band after settling: max |e| over the last `tail_s` of
  the record (the paper's "positioning accuracy").
Sine input (tracking): max |xr - x| and e_rms = sqrt(mean(e^2)), over whole periods
after the first period.
"""

from __future__ import annotations

import math

import numpy as np


def step_metrics(t_s: np.ndarray, xr_m: np.ndarray, x_m: np.ndarray, t_step_s: float, start_m: float,
                 target_m: float, band_m: float = 100e-9, tail_s: float = 0.2) -> dict[str, float]:
    t = np.asarray(t_s, dtype=float)
    x = np.asarray(x_m, dtype=float)
    height = target_m - start_m
    if height == 0.0:
        raise ValueError("step height is zero")
    after = t >= t_step_s
    ta, xa = t[after], x[after]
    frac = (xa - start_m) / height             # 0 -> 1 along the step, sign-free
    def first_cross(level: float) -> float:
        idx = np.flatnonzero(frac >= level)
        if idx.size == 0:
            return math.nan
        j = int(idx[0])
        if j == 0:
            return float(ta[0])
        # linear interpolation between samples
        f0, f1 = frac[j - 1], frac[j]
        return float(ta[j - 1] + (level - f0) / (f1 - f0) * (ta[j] - ta[j - 1]))
    t10, t90 = first_cross(0.1), first_cross(0.9)
    tr = t90 - t10
    os_pct = max(0.0, float(np.max(frac) - 1.0) * 100.0)
    err = np.abs(target_m - xa)
    outside = np.flatnonzero(err >= band_m)
    if outside.size == 0:
        ts = 0.0
    elif outside[-1] == err.size - 1:
        ts = float(ta[-1] - t_step_s)         # never settled: the record length (as the paper's 1.799 s)
    else:
        ts = float(ta[outside[-1] + 1] - t_step_s)
    tail = ta >= ta[-1] - tail_s
    accuracy = float(np.max(err[tail]))
    return {"tr_s": tr, "os_pct": os_pct, "ts_s": ts, "accuracy_m": accuracy}


def sine_metrics(t_s: np.ndarray, xr_m: np.ndarray, x_m: np.ndarray, frequency_hz: float,
                 t_start_s: float = 0.0) -> dict[str, float]:
    """Tracking indexes over the whole periods after the first one."""
    t = np.asarray(t_s, dtype=float)
    e = np.asarray(xr_m, dtype=float) - np.asarray(x_m, dtype=float)
    period = 1.0 / frequency_hz
    n_periods = math.floor((t[-1] - t_start_s) / period + 1e-9)
    if n_periods < 2:
        raise ValueError("need at least two whole periods of sine to skip the first")
    sel = (t >= t_start_s + period) & (t < t_start_s + n_periods * period)
    es = e[sel]
    return {"max_err_m": float(np.max(np.abs(es))), "e_rms_m": float(np.sqrt(np.mean(es * es)))}
