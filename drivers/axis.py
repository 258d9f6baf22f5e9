"""The `hw` HAL backend: the laser interferometer (position y of eq. 1) and the CiA 402
VCM amplifier (current i of eq. 1) behind hal.interfaces.Axis.

`make_hw_axis(section)` takes the `[hw]` table of a deployment config (schema in
drivers.config). Start-up runs before the loop and raises HalError naming the device;
`read()`/`write()` are tick-safe and report problems through `fault_code`.
"""

from __future__ import annotations

from typing import Any

from hal.errors import FAULT_NONE, HalError
from hal.interfaces import ACTIVE, UNCONFIGURED, Axis
from drivers import cia402_framing as f
from drivers.amplifier import Amplifier
from drivers.config import HwConfig, hw_config
from drivers.interferometer import Interferometer


class HwAxis(Axis):
    """Interferometer + amplifier. Units: m, A, s."""

    name = "hw"

    def __init__(self, cfg: HwConfig, bus_factory: Any = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.interferometer = Interferometer(cfg.interferometer)
        self.amplifier = Amplifier(cfg.amplifier, bus_factory=bus_factory)

    # -- lifecycle -----------------------------------------------------------------------
    def _configure(self) -> None:
        cfg = self.cfg
        budget_s = cfg.interferometer.frame_timeout_s + cfg.amplifier.tpdo_deadline_s
        if budget_s >= self.period_s:
            raise HalError(
                f"interferometer frame_timeout_s + amplifier tpdo_deadline_s = {budget_s * 1e6:.0f} us "
                f"leaves nothing of the {self.period_s * 1e6:.0f} us period", code="config", device=self.name)
        ifm, amp = self.interferometer, self.amplifier
        try:
            ifm.open(self.period_s)
            ifm.identify()
            if cfg.interferometer.zero_on_configure:
                ifm.zero()
            ifm.check_status()
            amp.open()
            amp.start()
        except BaseException:
            amp.close()
            ifm.close()
            raise

    def _enable(self) -> None:
        self.interferometer.resync()
        self.amplifier.enable_sequence()

    def _disable(self) -> None:
        self.amplifier.disable()

    def _reset(self) -> bool:
        ifm, amp = self.interferometer, self.amplifier
        try:
            ifm.resync()
            ifm.check_status()
        except HalError as exc:
            self.fault_detail = str(exc)
            return False
        if not amp.fault_reset():
            self.fault_detail = f"{amp.device}: still in fault ({amp._sw_text()}, {amp._emcy_text()})"
            return False
        ifm.resync()
        return True

    def _close(self) -> None:
        try:
            self.amplifier.close()
        finally:
            self.interferometer.close()

    # -- hot path --------------------------------------------------------------------------------
    def read(self) -> float:
        """Trigger the interferometer, return the position [m]. Tick-safe. On a timeout,
        bad frame or beam loss: fault_code FAULT_SENSOR / FAULT_BEAM and the last good
        position (a tolerated single bad frame also returns the last good position)."""
        ifm = self.interferometer
        if self.state == UNCONFIGURED:
            return ifm.position_m
        code = ifm.sample()
        if code != FAULT_NONE:
            self.set_fault(code, ifm.detail)
        return ifm.position_m

    def write(self, current_a: float) -> None:
        """Send this tick's current [A] and check the drive's answer. Tick-safe. Unless
        active: zero current and controlword shutdown. EMCY, a fault statusword, a lost
        operational state or a missing TPDO1 -> FAULT_ACTUATOR."""
        state = self.state
        if state == UNCONFIGURED:
            return
        amp = self.amplifier
        if state == ACTIVE:
            code = amp.exchange(f.CW_ENABLE_OPERATION, current_a)
        else:
            code = amp.exchange(f.CW_SHUTDOWN, 0.0)
        if code != FAULT_NONE:
            self.set_fault(code, amp.detail)
            amp.disable()

    # -- diagnostics (not tick-safe) ----------------------------------------------------------------
    def describe(self) -> dict[str, Any]:
        ifm, amp = self.interferometer, self.amplifier
        return {
            "interferometer": ifm.device, "identity": ifm.identity, "m_per_count": ifm.m_per_count,
            "bad_frames": ifm.bad_frames, "late_frames": ifm.late_frames,
            "amplifier": amp.device, "statusword": amp.statusword, "nmt_state": amp.nmt_state,
            "last_emcy": amp.last_emcy_code, "missed_tpdo": amp.missed_tpdo,
        }


def make_hw_axis(section: dict[str, Any], **kwargs: Any) -> HwAxis:
    """Factory of the `hw` backend (hal.registry). `section` is the `[hw]` table;
    kwargs: `where` (config file name for messages), `bus_factory` (tests); `seed` and
    `params`, which the registry may pass to every backend, mean nothing to hardware."""
    where = kwargs.pop("where", "[hw]")
    bus_factory = kwargs.pop("bus_factory", None)
    kwargs.pop("seed", None)
    kwargs.pop("params", None)
    if kwargs:
        raise TypeError(f"make_hw_axis: unknown arguments {sorted(kwargs)}")
    return HwAxis(hw_config(section, where), bus_factory=bus_factory)
