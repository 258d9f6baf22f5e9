"""The in-process "sim" HAL backend: a hal.interfaces.Axis over the emulated friction
stage (sim_backend.plant.FrictionStage), with the computation delay of eq. 3 (the z^-1
between the sample and the applied current) and fault injection for tests.

Timing: read() k+1 advances the plant by exactly one period from read instant k. The
current written after read k is applied `delay_periods * period_s` after read k's
instant (delay 1.0: from read k+1 on; delay 0.5: half way; 0: at once).
"""

from __future__ import annotations

from typing import Any

from hal.config import from_mapping
from hal.errors import FAULT_NONE, HalError
from hal.interfaces import ACTIVE, Axis
from sim_backend.params import StageParams
from sim_backend.plant import FrictionStage

#: period of the stage before configure() sets the loop's period [s]
DEFAULT_PERIOD_S = 400e-6


class SimAxis(Axis):
    """Emulated axis. Units: m, A, s. `stage` is the FrictionStage (for tests/traces)."""

    name = "sim"

    def __init__(self, params: StageParams | None = None, *, seed: int = 0) -> None:
        super().__init__()
        self.params = params if params is not None else StageParams()
        self.stage = FrictionStage(self.params, DEFAULT_PERIOD_S, seed=seed)
        self._pending_a = 0.0        # command written since the last read
        self._t_before_s = 0.0       # part of the period run with the old current
        self._t_after_s = 0.0        # part run with the new one
        self._last_good_m = self.stage.measure()
        self._inj_code = FAULT_NONE
        self._inj_detail = ""
        self._drop = 0               # reads still to answer with the last good position

    # -- fault injection (not tick-safe; tests and the service) ---------------------------
    def inject_fault(self, code: int, detail: str) -> None:
        """Make the next read() latch fault `code` (e.g. FAULT_BEAM, "beam lost") and
        keep doing so until clear_injected_fault()."""
        self._inj_detail = detail
        self._inj_code = code

    def drop_frames(self, n: int) -> None:
        """Make the next `n` reads return the last good position with `stale` set, as
        the hw driver does for bad frames within its tolerance (the stage moves on)."""
        self._drop = int(n)

    def clear_injected_fault(self) -> None:
        """Remove the injected cause; reset() then succeeds."""
        self._inj_code = FAULT_NONE
        self._inj_detail = ""

    # -- hot path -----------------------------------------------------------------------------
    def read(self) -> float:
        """Advance the plant by one period, apply the pending command at the delay
        instant, and return the interferometer position [m]. Tick-safe."""
        stage = self.stage
        t_before = self._t_before_s
        t_after = self._t_after_s
        if t_before > 0.0:
            stage.advance(t_before)
        stage.set_current(self._pending_a)   # the z^-1 (or fraction) of eq. 3
        if t_after > 0.0:
            stage.advance(t_after)
        if self._inj_code != FAULT_NONE:
            self.stale = False               # a fault, not a tolerated bad frame (as the hw driver)
            self.set_fault(self._inj_code, self._inj_detail)
            return self._last_good_m
        if self._drop > 0:
            self._drop -= 1
            self.stale = True
            return self._last_good_m
        self.stale = False
        x = stage.measure()
        self._last_good_m = x
        return x

    def skip(self, periods: int) -> None:
        """`periods` periods passed without a tick (an overrun of the loop): the stage
        moves on under the last command, as a real stage does while its drive holds the
        current. The loop calls this before read(). Tick-safe."""
        stage = self.stage
        stage.set_current(self._pending_a)
        for _ in range(periods):
            stage.advance(self.period_s)

    def write(self, current_a: float) -> None:
        """Store the coil current command [A] (0.0 unless active). Tick-safe."""
        if self.state == ACTIVE:
            self._pending_a = current_a
        else:
            self._pending_a = 0.0

    # -- backend hooks ----------------------------------------------------------------------
    def _configure(self) -> None:
        if not self.period_s > 0.0:
            raise HalError(f"period must be > 0 s, got {self.period_s!r}", code="config", device="sim stage")
        self.stage.set_period(self.period_s)
        d = self.params.delay_periods
        self._t_before_s = d * self.period_s
        self._t_after_s = self.period_s - self._t_before_s
        self._pending_a = 0.0
        self.stage.set_current(0.0)

    def _enable(self) -> None:
        self._pending_a = 0.0
        self.stage.set_current(0.0)

    def _disable(self) -> None:
        # command and applied current to zero at once (no delay for the safe state)
        self._pending_a = 0.0
        self.stage.set_current(0.0)

    def _reset(self) -> bool:
        return self._inj_code == FAULT_NONE


def make_sim_axis(section: dict[str, Any], *, params: StageParams | None = None, seed: int = 0) -> SimAxis:
    """Registry factory: `section` is the [stage] TOML table (StageParams keys, strict);
    `params`, when given, overrides it."""
    if params is None:
        params = from_mapping(StageParams, dict(section or {}), "[stage]")
    return SimAxis(params, seed=seed)
