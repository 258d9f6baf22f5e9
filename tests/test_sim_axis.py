"""The "sim" HAL backend: computation delay of eq. 3, lifecycle, fault injection,
config and registry."""

from __future__ import annotations

import pytest

from hal.errors import FAULT_BEAM, FAULT_NONE, ConfigError, HalError
from hal.interfaces import ACTIVE, FAULT, INACTIVE
from hal.registry import make_axis
from sim_backend.axis import SimAxis, make_sim_axis
from sim_backend.params import StageParams

T = 400e-6


def active_axis(**params) -> SimAxis:
    ax = make_sim_axis({}, params=StageParams(**params))
    ax.configure(T)
    ax.enable()
    return ax


def step_response_reads(delay: float, k: int = 5, current_a: float = 2.0, n: int = 4) -> list[float]:
    """Reads 0..k+n; `current_a` written after read k only (zero otherwise)."""
    ax = active_axis(delay_periods=delay)
    out = []
    for j in range(k + n + 1):
        out.append(ax.read())
        ax.write(current_a if j == k else 0.0)
    return out


def test_delay_one_period() -> None:
    ref = step_response_reads(1.0, current_a=0.0)
    got = step_response_reads(1.0)
    assert set(ref) == {0.0}
    assert got[6] == ref[6]                  # read k+1: not yet applied
    assert got[7] > ref[7] + 20e-9           # read k+2: applied during (k+1, k+2]


def test_delay_zero_and_half() -> None:
    d0 = step_response_reads(0.0)
    dh = step_response_reads(0.5)
    assert d0[5] == 0.0 and d0[6] > 20e-9   # applied at once: read k+1 changes
    # applied for the second half only: displacement ~ (T/2)^2 / T^2 = 1/4 of delay 0
    assert 0.15 < dh[6] / d0[6] < 0.4


def test_read_advances_one_period() -> None:
    ax = active_axis()
    for _ in range(10):
        ax.read()
    assert ax.stage.time_s == pytest.approx(10 * T)


def test_write_ignored_unless_active() -> None:
    ax = make_sim_axis({})
    ax.configure(T)
    assert ax.state == INACTIVE
    for _ in range(5):
        ax.write(3.0)
        x = ax.read()
    assert ax.stage.applied_current_a == 0.0
    assert x == 0.0 and ax.stage.position_m == 0.0


def test_disable_zeroes_current_at_once() -> None:
    ax = active_axis()
    for _ in range(3):
        ax.read()
        ax.write(2.0)
    assert ax.stage.applied_current_a == 2.0
    ax.write(2.0)
    ax.disable()
    assert ax.state == INACTIVE
    assert ax.stage.applied_current_a == 0.0          # before any further read
    assert ax.stage.commanded_current_a == 0.0
    ax.read()
    assert ax.stage.applied_current_a == 0.0          # the pending 2 A is gone too
    ax.disable()                                      # idempotent


def test_injected_beam_fault_latches_until_cleared() -> None:
    ax = active_axis()
    for _ in range(20):
        last = ax.read()
        ax.write(1.0)
    assert last > 0.0
    ax.inject_fault(FAULT_BEAM, "beam lost")
    x = ax.read()
    assert x == last                                  # last good position
    assert ax.stage.position_m > last                 # while the table moved on
    assert ax.state == FAULT and ax.fault_code == FAULT_BEAM and ax.fault_detail == "beam lost"
    ax.write(1.0)
    ax.read()
    assert ax.stage.applied_current_a == 0.0          # no current in fault
    assert ax.reset() is False and ax.state == FAULT
    ax.clear_injected_fault()
    assert ax.reset() is True
    assert ax.state == INACTIVE and ax.fault_code == FAULT_NONE
    fresh = ax.read()
    assert fresh > last and ax.state == INACTIVE
    ax.enable()
    assert ax.state == ACTIVE


def test_a_fault_during_dropped_frames_is_a_fault_not_a_stale_position() -> None:
    ax = active_axis()
    ax.read()
    ax.drop_frames(5)
    ax.read()
    assert ax.stale and ax.state == ACTIVE            # tolerated: the last good position, marked
    ax.inject_fault(FAULT_BEAM, "beam lost")
    ax.read()
    assert ax.state == FAULT and not ax.stale         # as the hw driver: a fault clears the mark


def test_configure_rejects_bad_period() -> None:
    with pytest.raises(HalError):
        make_sim_axis({}).configure(0.0)


def test_make_sim_axis_config() -> None:
    with pytest.raises(ConfigError, match="mass_kgg"):
        make_sim_axis({"mass_kgg": 21.0})
    with pytest.raises(ConfigError, match="delay_periods"):
        make_sim_axis({"delay_periods": 2.0})
    ax = make_sim_axis({"mass_kg": 21.0, "sensor_noise_m": 1e-9}, seed=3)
    assert ax.params.mass_kg == 21.0 and ax.stage.seed == 3
    over = make_sim_axis({"mass_kg": 21.0}, params=StageParams(mass_kg=5.0))
    assert over.params.mass_kg == 5.0


def test_registry_builds_sim() -> None:
    ax = make_axis("sim", {})
    assert isinstance(ax, SimAxis) and ax.name == "sim"
    ax.configure(T)
    ax.enable()
    ax.read()
    ax.write(0.5)
    ax.close()
    assert ax.stage.applied_current_a == 0.0
