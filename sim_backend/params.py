"""Parameters of the emulated friction stage (Table 1 of the paper as defaults) and
the robustness conditions of section 4 (mass x2; Coulomb x4 with viscous x2).

Every field carries its unit in its name. Loaded strictly from the [stage] table of a
TOML file by hal.config.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from hal.config import rng
from hal.errors import ConfigError


@dataclass(frozen=True)
class StageParams:
    # -- eq. 1: M x'' = Kf i - cn x' - F_friction + F_dist ---------------------------
    mass_kg: float = field(default=10.5, metadata=rng(1e-3, 1e3, "table mass M"))
    force_constant_n_per_a: float = field(default=6.12, metadata=rng(1e-3, 1e3, "VCM force constant Kf"))
    viscous_n_s_per_m: float = field(default=9.3, metadata=rng(0.0, 1e5, "viscous damping cn"))
    # -- friction of the greased plastic bar: LuGre (Coulomb, Stribeck, pre-sliding) -
    coulomb_n: float = field(default=0.35, metadata=rng(0.0, 100.0, "Coulomb friction Fc (Ffmax)"))
    static_n: float = field(default=0.42, metadata=rng(0.0, 100.0, "static (break-away) friction Fs >= Fc"))
    stribeck_velocity_m_per_s: float = field(default=1.0e-3, metadata=rng(1e-9, 1.0, "Stribeck velocity vs"))
    bristle_stiffness_n_per_m: float = field(default=1.0e5, metadata=rng(1.0, 1e10, "LuGre sigma0"))
    bristle_damping_n_s_per_m: float = field(default=300.0, metadata=rng(0.0, 1e7, "LuGre sigma1"))
    # -- amplifier --------------------------------------------------------------------
    current_limit_a: float = field(default=6.0, metadata=rng(0.0, 100.0, "amplifier current limit"))
    voltage_limit_v: float = field(default=40.0, metadata=rng(0.0, 1000.0, "amplifier voltage limit"))
    coil_resistance_ohm: float = field(default=4.0, metadata=rng(0.0, 1e3, "coil resistance (voltage limit)"))
    back_emf_v_s_per_m: float = field(default=6.12, metadata=rng(0.0, 1e3, "back-emf constant (= Kf in SI)"))
    # -- mechanics ----------------------------------------------------------------------
    travel_limit_m: float = field(default=22e-3, metadata=rng(0.0, 1.0, "hard end of travel, +-"))
    # -- sensor ---------------------------------------------------------------------------
    sensor_resolution_m: float = field(default=632.9914e-9 / 512.0, metadata=rng(1e-12, 1e-3, "interferometer count"))
    sensor_noise_m: float = field(default=0.0, metadata=rng(0.0, 1e-3, "rms noise added before quantisation"))
    # -- timing -----------------------------------------------------------------------------
    delay_periods: float = field(default=1.0, metadata=rng(0.0, 1.0, "computation delay read->apply, in periods (eq. 3: 1)"))
    substeps: int = field(default=8, metadata=rng(1, 1000, "integration sub-steps per period"))
    # -- variations and disturbances (section 4) ----------------------------------------------
    mass_scale: float = field(default=1.0, metadata=rng(0.01, 100.0, "multiplies mass_kg"))
    coulomb_scale: float = field(default=1.0, metadata=rng(0.0, 100.0, "multiplies coulomb_n and static_n"))
    viscous_scale: float = field(default=1.0, metadata=rng(0.0, 100.0, "multiplies viscous_n_s_per_m"))
    disturbance_force_n: float = field(default=0.0, metadata=rng(-100.0, 100.0, "constant external force"))
    initial_position_m: float = field(default=0.0, metadata=rng(-1.0, 1.0, "table position at start"))

    def with_condition(self, name: str) -> "StageParams":
        """The paper's robustness conditions by name (see CONDITIONS)."""
        if name not in CONDITIONS:
            raise ConfigError(f"unknown stage condition {name!r}; known: {', '.join(CONDITIONS)}")
        return dataclasses.replace(self, **CONDITIONS[name])

    # effective values (after the scale factors)
    @property
    def m_eff_kg(self) -> float:
        return self.mass_kg * self.mass_scale

    @property
    def fc_eff_n(self) -> float:
        return self.coulomb_n * self.coulomb_scale

    @property
    def fs_eff_n(self) -> float:
        return self.static_n * self.coulomb_scale

    @property
    def cn_eff_n_s_per_m(self) -> float:
        return self.viscous_n_s_per_m * self.viscous_scale


#: section 4: "default", "mass_x2", "friction_x4" (Coulomb x4 with viscous x2)
CONDITIONS: dict[str, dict[str, float]] = {
    "default": {},
    "mass_x2": {"mass_scale": 2.0},
    "friction_x4": {"coulomb_scale": 4.0, "viscous_scale": 2.0},
}
