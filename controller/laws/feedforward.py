"""Feedforward from the reference, beyond the paper (its section 5 names the removal
of the friction effect on tracking as future work): a current added to the output of
any law (AR-CM, CM, PDDO) that gives the stage the force the reference needs, so that
the feedback law only corrects what the model does not explain.

Eq. 1 solved for the current along the reference (all terms in m/s^2, divided by K):

    i_ff = (xr'' + alpha xr' + f_fr) / K                                  (FF-1)

    f_fr = k0 z + d1 dz/dt                 LuGre friction per unit mass    (FF-2)
    dz/dt = xr' - k0 |xr'| z / g(xr')      the bristle driven by the reference
    g(v)  = fc + (fs - fc) exp(-(v/vs)^2)  Coulomb fc, static fs, Stribeck speed vs

with K = Kf/M, alpha = cn/M, fc = Fc/M, fs = Fs/M, k0 = sigma0/M, d1 = sigma1/M, all
identified from the design procedure's open-loop record (controller.design.procedure
.identify_friction). FF-2 is advanced once per tick with the exact solution for a
constant speed over the reference's displacement dx of the period,

    z <- z_ss + (z - z_ss) exp(-k0 |dx| / g(v)),   z_ss = sign(v) g(v) / k0   (FF-3)

(the plant's own LuGre step, sim_backend/friction.py). If the stage follows the
reference, its bristle state is this z; after a move the model keeps the holding force
the deflected bristle needs at rest (a tanh(v) friction term would drop it to zero and
let the stage spring back by the pre-sliding distance, ~3.4 um here).

The reference is sampled `lead_s` ahead (Reference.ahead): the current written in tick
k acts over the next period after the one-period computation delay (eq. 3), i.e. around
t + 1.5 T. `current(pva)` is tick-safe: float arithmetic and math.exp only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from hal.config import rng
from hal.errors import ConfigError
from hal import config as cfg

#: exp(-x) below float resolution of anything it multiplies (as sim_backend.friction)
_EXP_CUTOFF = 40.0


@dataclass(frozen=True)
class FeedforwardDesign:
    """The [feedforward] table of a design file (config/design/*.toml). Every value is
    identified from the same open-loop record as the NCT (docs/design-procedure.md,
    "Feedforward"); accelerations are forces per unit mass."""
    gain_m_per_s2_per_a: float = field(metadata=rng(1e-6, 1e6, "K = Kf/M, as the [design] table's"))
    alpha_1_per_s: float = field(metadata=rng(0.0, 1e4, "viscous term cn/M"))
    coulomb_m_per_s2: float = field(metadata=rng(0.0, 1e3, "Coulomb friction Fc/M"))
    static_m_per_s2: float = field(metadata=rng(0.0, 1e3, "friction at zero speed Fs/M (Stribeck)"))
    stribeck_velocity_m_per_s: float = field(metadata=rng(1e-9, 1.0, "speed over which friction falls from Fs to Fc"))
    presliding_stiffness_1_per_s2: float = field(metadata=rng(1.0, 1e12, "bristle stiffness sigma0/M"))
    presliding_damping_1_per_s: float = field(metadata=rng(0.0, 1e6, "bristle damping sigma1/M"))
    #: look-ahead of the reference in periods: the 1-period delay + half the ZOH period
    lead_periods: float = field(default=1.5, metadata=rng(0.0, 10.0, "reference look-ahead, periods"))
    #: how the friction values were identified - informative only
    source: str = ""

    @property
    def presliding_distance_m(self) -> float:
        """fs / k0 = Fs / sigma0: travel over which friction builds up after a reversal."""
        return self.static_m_per_s2 / self.presliding_stiffness_1_per_s2


def load_feedforward(path: str | Path) -> FeedforwardDesign | None:
    """The [feedforward] table of a design file, strictly; None if the file has none
    (a design made before feedforward existed)."""
    data = cfg.read_toml(path)
    if "feedforward" not in data:
        return None
    return cfg.from_mapping(FeedforwardDesign, data["feedforward"], f"{path} [feedforward]")


def feedforward_lines(ffd: FeedforwardDesign) -> list[str]:
    """The [feedforward] table as TOML lines (controller.laws.design_data.save_design)."""
    import json
    out = ["[feedforward]"]
    for name in FeedforwardDesign.__dataclass_fields__:
        v = getattr(ffd, name)
        out.append(f"{name} = {json.dumps(v) if isinstance(v, str) else repr(float(v))}")
    return out


class Feedforward:
    """FF-1..FF-3 on the reference; `enabled` is switched outside the tick.

    Telemetry: `current_a` (the last i_ff, also the recorder's i_ff channel),
    `disturbance_a` (its viscous + friction part, which a disturbance observer must not
    count twice: controller.laws.pddo),
    `friction_m_per_s2` (f_fr), `bristle_m` (z)."""

    def __init__(self, design: FeedforwardDesign, period_s: float) -> None:
        if not period_s > 0.0:
            raise ConfigError(f"feedforward: period_s must be > 0, got {period_s}")
        self.design = design
        self.period_s = float(period_s)
        self.lead_s = design.lead_periods * self.period_s
        self.enabled = False
        self._inv_k = 1.0 / design.gain_m_per_s2_per_a
        self._alpha = design.alpha_1_per_s
        self._fc = design.coulomb_m_per_s2
        self._dfs = design.static_m_per_s2 - design.coulomb_m_per_s2
        self._inv_vs = 1.0 / design.stribeck_velocity_m_per_s
        self._k0 = design.presliding_stiffness_1_per_s2
        self._inv_k0 = 1.0 / design.presliding_stiffness_1_per_s2
        self._d1_over_t = design.presliding_damping_1_per_s / self.period_s
        self.bristle_m = 0.0
        self.friction_m_per_s2 = 0.0
        self.current_a = 0.0
        self.disturbance_a = 0.0
        self._p_prev_m = 0.0

    def reset(self, xr_m: float) -> None:
        """At rest at xr_m with the bristle relaxed (not tick-safe)."""
        self.bristle_m = 0.0
        self.friction_m_per_s2 = 0.0
        self.current_a = 0.0
        self.disturbance_a = 0.0
        self._p_prev_m = float(xr_m)

    def current(self, ref) -> float:
        """i_ff [A] for the reference sample `ref` (a trajectory.Pva: p_m, v_m_per_s,
        a_m_per_s2), one call per tick. Tick-safe."""
        p = ref.p_m
        v = ref.v_m_per_s
        dx = p - self._p_prev_m
        self._p_prev_m = p
        z = self.bristle_m
        zn = z
        if v != 0.0:
            w2 = v * self._inv_vs
            w2 = w2 * w2
            g = self._fc + self._dfs * math.exp(-w2) if w2 < _EXP_CUTOFF else self._fc    # g(v)
            zs = g * self._inv_k0 if v > 0.0 else -g * self._inv_k0                          # z_ss
            r = self._k0 * (dx if dx > 0.0 else -dx)
            zn = zs if r >= _EXP_CUTOFF * g else zs + (z - zs) * math.exp(-r / g)            # FF-3
        f = self._k0 * zn + self._d1_over_t * (zn - z)                                       # FF-2
        self.bristle_m = zn
        self.friction_m_per_s2 = f
        d = (self._alpha * v + f) * self._inv_k          # the viscous + friction part of FF-1
        i = ref.a_m_per_s2 * self._inv_k + d                                                  # FF-1
        self.disturbance_a = d
        self.current_a = i
        return i
