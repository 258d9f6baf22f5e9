"""The NCTF design file: what the design procedure (section 3.2, steps I-IV) produces
and what the CM / AR-CM laws consume. Stored as TOML in config/design/.

Curves are odd functions stored for the positive half only:
    NCT        e'_NCT = N(e)  = -sign(e)  * h(|e|),   h from (nct_e_m, nct_de_m_per_s)
    delta-block e''_d = A(e') = -sign(e') * g(|e'|),  g from (delta_de_m_per_s, delta_dde_m_per_s2)
Both tables start at (0, 0), increase strictly in x, and are interpolated linearly;
beyond the last point the last value is held (a speed / deceleration limit).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from hal.config import rng
from hal.errors import ConfigError
from hal import config as cfg


def pi_gains(zeta: float, wn_rad_per_s: float, k_m_per_s2_per_a: float) -> tuple[float, float]:
    """(Kp [A s/m], Ki [A/m]) = (2 zeta wn / K, wn^2 / K), eq. 3's Gc."""
    return 2.0 * zeta * wn_rad_per_s / k_m_per_s2_per_a, wn_rad_per_s ** 2 / k_m_per_s2_per_a


def stopping_distance_m(v: float, mass_kg: float, cn: float, fc: float) -> float:
    """Distance to stop from speed v >= 0 with zero input, M v' = -cn v - Fc (eq. 1 with
    i = 0; cn > 0, Fc > 0): the NCT of the paper's design and the open-loop experiment's
    coasting part."""
    return (mass_kg / cn) * (v - (fc / cn) * math.log1p(cn * v / fc))


@dataclass(frozen=True)
class NctfDesign:
    beta_1_per_s: float = field(metadata=rng(1e-3, 1e6, "NCT slope near the origin"))
    delta_1_per_s: float = field(metadata=rng(1e-3, 1e6, "delta-block slope near the origin (= beta)"))
    td_s: float = field(metadata=rng(0.0, 10.0, "derivative filter time constant, 1/(2 beta)"))
    n: int = field(metadata=rng(1, 100, "lambda = 1/(n beta)"))
    lambda_s: float = field(metadata=rng(0.0, 10.0, "AR gain lambda"))
    zeta: float = field(metadata=rng(1e-3, 10.0, "PI design damping ratio"))
    wn_rad_per_s: float = field(metadata=rng(1e-3, 1e5, "PI design natural frequency"))
    gain_m_per_s2_per_a: float = field(metadata=rng(1e-6, 1e6, "plant gain K (initial acceleration per ampere)"))
    kp_a_s_per_m: float = field(metadata=rng(0.0, 1e9, "PI proportional gain, 2 zeta wn / K"))
    ki_a_per_m: float = field(metadata=rng(0.0, 1e12, "PI integral gain, wn^2 / K"))
    nct_e_m: list[float] = field(default_factory=list)
    nct_de_m_per_s: list[float] = field(default_factory=list)
    delta_de_m_per_s: list[float] = field(default_factory=list)
    delta_dde_m_per_s2: list[float] = field(default_factory=list)
    #: how this file was made (command line, backend, date) - informative only
    source: str = ""

    def with_n(self, n: int) -> "NctfDesign":
        """The design with lambda = 1/(n beta) (section 3.2 IV)."""
        return dataclasses.replace(self, n=n, lambda_s=1.0 / (n * self.beta_1_per_s))

    def with_wn(self, wn_rad_per_s: float) -> "NctfDesign":
        """The design with another PI natural frequency, gains re-derived (eq. 3's Gc)."""
        kp, ki = pi_gains(self.zeta, wn_rad_per_s, self.gain_m_per_s2_per_a)
        return dataclasses.replace(self, wn_rad_per_s=wn_rad_per_s, kp_a_s_per_m=kp, ki_a_per_m=ki)

    def __post_init__(self) -> None:
        for xs_name, ys_name in (("nct_e_m", "nct_de_m_per_s"), ("delta_de_m_per_s", "delta_dde_m_per_s2")):
            xs, ys = getattr(self, xs_name), getattr(self, ys_name)
            if len(xs) != len(ys) or len(xs) < 2:
                raise ConfigError(f"design: {xs_name} and {ys_name} must have the same length >= 2")
            if xs[0] != 0.0 or ys[0] != 0.0:
                raise ConfigError(f"design: {xs_name}/{ys_name} must start at (0, 0)")
            if any(b <= a for a, b in zip(xs, xs[1:])):
                raise ConfigError(f"design: {xs_name} must increase strictly")
            if any(y < 0 or not math.isfinite(y) for y in ys):
                raise ConfigError(f"design: {ys_name} must be finite and >= 0")


def load_design(path: str | Path) -> NctfDesign:
    return cfg.load(NctfDesign, path, section="design")


def _fmt_list(xs: list[float]) -> str:
    return "[" + ", ".join(repr(float(x)) for x in xs) + "]"


def save_design(design: NctfDesign, path: str | Path, header: str = "", feedforward=None) -> None:
    """Write the design as TOML (a plain writer: no extra dependency); with
    `feedforward` (a controller.laws.feedforward.FeedforwardDesign) also its [feedforward]
    table."""
    lines = []
    if header:
        lines += ["# " + ln for ln in header.splitlines()]
    lines.append("[design]")
    for name in NctfDesign.__dataclass_fields__:
        value = getattr(design, name)
        if isinstance(value, list):
            lines.append(f"{name} = {_fmt_list(value)}")
        elif isinstance(value, str):
            lines.append(f"{name} = {json.dumps(value)}")   # a JSON string is a valid TOML basic string
        else:
            lines.append(f"{name} = {value!r}")
    if feedforward is not None:
        from controller.laws.feedforward import feedforward_lines
        lines += ["", "# beyond the paper: feedforward from the reference (controller/laws/feedforward.py)"]
        lines += feedforward_lines(feedforward)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text("\n".join(lines) + "\n")
