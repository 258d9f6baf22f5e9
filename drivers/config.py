"""Schema of the `[hw]` table of a deployment config: the laser interferometer on a
serial line and the CiA 402 VCM amplifier on CAN. Loaded strictly (unknown key ->
ConfigError naming it) by hal.config.from_mapping.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from hal.config import from_mapping, path_in_file, rng


@dataclass(frozen=True)
class InterferometerConfig:
    port: str = field(default="/dev/ttyUSB0", metadata=rng(doc="serial device path or pyserial URL"))
    baudrate: int = field(default=3_000_000, metadata=rng(300, 50_000_000, "8N1 baud rate"))
    max_period_share: float = field(default=0.25, metadata=rng(0.01, 1.0, "max share of the period the request + frame may take on the wire"))
    frame_timeout_s: float = field(default=150e-6, metadata=rng(1e-6, 10.0, "wait for the answer to one trigger"))
    tty_wait: Literal["select", "fionread"] = field(default="select", metadata=rng(doc="how the tick waits for the frame: select() on the port (blocks, past the timeout, while the tty's kernel worker has bytes in flight) or FIONREAD every 20 us (never past the timeout); docs/devices.md"))
    startup_timeout_s: float = field(default=0.5, metadata=rng(1e-3, 30.0, "wait for identify / status answers before the loop"))
    bad_frame_tolerance: int = field(default=0, metadata=rng(0, 100, "consecutive bad frames (timeout, crc, seq, glitch) tolerated; beam loss never"))
    wavelength_vac_m: float = field(default=632.9914e-9, metadata=rng(100e-9, 20e-6, "laser vacuum wavelength"))
    n_air: float = field(default=1.0, metadata=rng(0.5, 2.0, "refractive index of air"))
    electronics: float = field(default=128.0, metadata=rng(1.0, 1e6, "electronic interpolation factor"))
    fold: float = field(default=4.0, metadata=rng(1.0, 64.0, "optical fold factor"))
    invert: bool = field(default=False, metadata=rng(doc="flip the sign of the position"))
    identity_prefix: str = field(default="", metadata=rng(doc="required start of the identify answer ('' = any)"))
    zero_on_configure: bool = field(default=False, metadata=rng(doc="send 'Z' at start-up (position 0 = where the stage is)"))
    require_reference: bool = field(default=False, metadata=rng(doc="refuse to start / fault when status bit 3 (no reference) is set"))


@dataclass(frozen=True)
class AmplifierConfig:
    """The CiA 402 drive: transport, what the driver writes and checks at start-up by SDO
    (drivers.canopen_setup), and the cyclic exchange (drivers.amplifier). Objects are
    named "0xIIII" or "0xIIII:SS" (sub-index, default 0)."""

    interface: Literal["socketcan", "socketcand", "virtual"] = "socketcan"
    channel: str = field(default="can0", metadata=rng(doc="CAN channel (socketcan: interface name)"))
    bitrate: int = field(default=1_000_000, metadata=rng(10_000, 1_000_000, "bus bit rate (socketcan: set with ip link); used for the bus-load check"))
    host: str = field(default="127.0.0.1", metadata=rng(doc="socketcand server (interface socketcand only)"))
    port: int = field(default=29536, metadata=rng(1, 65535, "socketcand port"))
    socketcand_raw: bool = field(default=True, metadata=rng(doc="socketcand: the loop reads/writes the TCP socket itself (drivers/socketcand_raw.py); false = python-can's recv/send"))
    node_id: int = field(default=1, metadata=rng(1, 127, "CANopen node id of the drive"))
    # -- identity (0x1000, 0x1018); -1 = not checked (printed in the start-up report) --------------
    eds: str = field(default="", metadata=rng(doc="the drive's EDS file: object names, PDO-mappable and size checks ('' = standard objects, sizes by SDO)"))
    device_type: int = field(default=-1, metadata=rng(-1, 0xFFFFFFFF, "0x1000 exactly (-1: only profile 402 in bits 0..15)"))
    vendor_id: int = field(default=-1, metadata=rng(-1, 0xFFFFFFFF, "0x1018:1"))
    product_code: int = field(default=-1, metadata=rng(-1, 0xFFFFFFFF, "0x1018:2"))
    revision_number: int = field(default=-1, metadata=rng(-1, 0xFFFFFFFF, "0x1018:3"))
    # -- mode, mapping, scaling -----------------------------------------------------------------------
    mode_of_operation: int = field(default=10, metadata=rng(-128, 127, "0x6060, checked on 0x6061 (10 = cyclic synchronous torque)"))
    rpdo1_mapping: tuple[str, ...] = field(default=("0x6040", "0x6071"), metadata=rng(doc="controlword, then the current (or torque) target"))
    tpdo1_mapping: tuple[str, ...] = field(default=("0x6041", "0x6078", "0x6077"), metadata=rng(doc="statusword, then the actual current; more objects are only reported"))
    target_a_per_lsb: float = field(default=0.0, metadata=rng(0.0, 1.0, "A per unit of the target object (0: per mille of rated current 0x6075, for 0x6071)"))
    actual_a_per_lsb: float = field(default=0.0, metadata=rng(0.0, 1.0, "A per unit of the actual-current object (0: per mille of 0x6075, for 0x6078/0x6077)"))
    current_limit_a: float = field(default=6.0, metadata=rng(0.0, 100.0, "driver-side clamp of the command (also limited by the drive's 0x6072/0x6073)"))
    # -- heartbeat and watchdog -----------------------------------------------------------------------------
    heartbeat_producer_s: float = field(default=0.1, metadata=rng(0.001, 65.0, "0x1017: the drive's heartbeat period"))
    heartbeat_max_age_s: float = field(default=0.35, metadata=rng(0.002, 100.0, "in the loop: no heartbeat for this long = actuator fault"))
    watchdog: Literal["rpdo_event_timer", "heartbeat_consumer"] = field(default="rpdo_event_timer", metadata=rng(doc="what the drive monitors: RPDO1 (0x1400:5) or the master's heartbeat (0x1016)"))
    watchdog_timeout_s: float = field(default=5e-3, metadata=rng(1e-3, 65.0, "the drive reacts (0x6007) when RPDO1 / the master heartbeat stops for this long"))
    master_node_id: int = field(default=0x7F, metadata=rng(1, 127, "node id of this master's heartbeat (watchdog = heartbeat_consumer)"))
    master_heartbeat_s: float = field(default=1e-3, metadata=rng(1e-4, 10.0, "period of the master heartbeat sent from the tick (watchdog = heartbeat_consumer)"))
    abort_connection_option: int = field(default=1, metadata=rng(1, 3, "0x6007: 1 fault, 2 disable voltage, 3 quick stop"))
    # -- start-up and cyclic exchange ----------------------------------------------------------------------
    sdo_timeout_s: float = field(default=0.3, metadata=rng(1e-3, 10.0, "wait for one SDO answer"))
    boot_timeout_s: float = field(default=5.0, metadata=rng(0.0, 60.0, "wait for a booting drive to answer SDO"))
    step_timeout_s: float = field(default=0.1, metadata=rng(1e-3, 10.0, "wait per step of the enable sequence / for NMT operational"))
    tpdo_deadline_s: float = field(default=300e-6, metadata=rng(0.0, 1.0, "in-tick wait for the TPDO1 of this tick's SYNC (0 = none: taken at the next tick's drain, needs tpdo_accept_late)"))
    tpdo_accept_late: bool = field(default=False, metadata=rng(doc="a TPDO1 that arrives before the next tick's RPDO1 still counts"))
    tpdo_miss_tolerance: int = field(default=0, metadata=rng(0, 100, "consecutive missing TPDO1 tolerated"))
    max_bus_load: float = field(default=0.75, metadata=rng(0.01, 1.0, "refuse a mapping whose RPDO1 + SYNC + TPDO1 (+ heartbeats) per period exceed this share of the bus"))
    emcy_warnings: tuple[int, ...] = field(default=(), metadata=rng(0, 0xFFFF, "EMCY codes of this drive that are warnings (besides 0x8110, 0x8120)"))


@dataclass(frozen=True)
class HwConfig:
    interferometer: InterferometerConfig = field(default_factory=InterferometerConfig)
    amplifier: AmplifierConfig = field(default_factory=AmplifierConfig)


def with_resolved_paths(section: dict[str, Any], base_dir: str | Path) -> dict[str, Any]:
    """The [hw] table with its file paths ([amplifier] eds) made absolute against
    `base_dir`, the directory of the file the table is in: as every path in a config
    file, never the working directory of whoever starts the service."""
    amp = section.get("amplifier")
    eds = amp.get("eds") if isinstance(amp, dict) else None
    if not isinstance(eds, str) or not eds:
        return section
    return {**section, "amplifier": {**amp, "eds": path_in_file(eds, base_dir)}}


def hw_config(section: dict[str, Any], where: str = "[hw]") -> HwConfig:
    return from_mapping(HwConfig, section, where)
