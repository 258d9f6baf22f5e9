"""Schema of the `[hw]` table of a deployment config: the laser interferometer on a
serial line and the CiA 402 VCM amplifier on CAN. Loaded strictly (unknown key ->
ConfigError naming it) by hal.config.from_mapping.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from hal.config import from_mapping, rng


@dataclass(frozen=True)
class InterferometerConfig:
    port: str = field(default="/dev/ttyUSB0", metadata=rng(doc="serial device path or pyserial URL"))
    baudrate: int = field(default=3_000_000, metadata=rng(300, 50_000_000, "8N1 baud rate"))
    max_period_share: float = field(default=0.25, metadata=rng(0.01, 1.0, "max share of the period the request + frame may take on the wire"))
    frame_timeout_s: float = field(default=150e-6, metadata=rng(1e-6, 10.0, "wait for the answer to one trigger"))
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
    interface: Literal["socketcan", "socketcand", "virtual"] = "socketcan"
    channel: str = field(default="can0", metadata=rng(doc="CAN channel (socketcan: interface name)"))
    bitrate: int = field(default=1_000_000, metadata=rng(10_000, 1_000_000, "bus bit rate (socketcan: set with ip link)"))
    host: str = field(default="127.0.0.1", metadata=rng(doc="socketcand server (interface socketcand only)"))
    port: int = field(default=29536, metadata=rng(1, 65535, "socketcand port"))
    node_id: int = field(default=1, metadata=rng(1, 127, "CANopen node id of the drive"))
    tpdo_deadline_s: float = field(default=300e-6, metadata=rng(0.0, 1.0, "in-tick wait for this tick's TPDO1"))
    tpdo_accept_late: bool = field(default=False, metadata=rng(doc="a TPDO1 that arrives before the next write() still counts"))
    tpdo_miss_tolerance: int = field(default=0, metadata=rng(0, 100, "consecutive missing TPDO1 tolerated"))
    step_timeout_s: float = field(default=0.1, metadata=rng(1e-3, 10.0, "wait per step of the enable sequence"))
    heartbeat_timeout_s: float = field(default=0.35, metadata=rng(0.0, 10.0, "wait for a heartbeat at start-up (0 = don't)"))
    current_limit_a: float = field(default=6.0, metadata=rng(0.0, 100.0, "driver-side clamp of the command"))


@dataclass(frozen=True)
class HwConfig:
    interferometer: InterferometerConfig = field(default_factory=InterferometerConfig)
    amplifier: AmplifierConfig = field(default_factory=AmplifierConfig)


def hw_config(section: dict[str, Any], where: str = "[hw]") -> HwConfig:
    return from_mapping(HwConfig, section, where)
