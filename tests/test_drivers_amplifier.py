"""The amplifier driver against a CiA 402 drive built here on `canopen.LocalNode` (not the
project's emulator): canopen's object dictionary, SDO server, NMT slave and heartbeat
producer, with a minimal 402 state machine, SYNC-latched RPDO1 and a TPDO1 per SYNC
written in this file from CiA 301/402 (the mapping is whatever the driver wrote by SDO).

Start-up, enable, a current round trip through the standard 0x6071/0x6078 scaling, a
wrong mapping refused naming the object, a drive in the wrong mode refused, 0x1017 = 0
at power-on accepted, EMCY warnings vs faults, heartbeat age, bus load; after any fault
the drive must only receive zero current with a non-enabling controlword. In-process on
python-can's virtual bus, and with the drive in another process over socketcand."""

from __future__ import annotations

import itertools
import json
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import canopen
import pytest
from canopen.objectdictionary import ODArray, ODRecord, ODVariable, ObjectDictionary
from canopen.objectdictionary import datatypes as dt
from canopen.sdo import SdoAbortedError

from drivers.amplifier import D_HB_AGE, Amplifier
from drivers.config import AmplifierConfig
from drivers import cia402_framing as f
from hal.errors import FAULT_ACTUATOR, FAULT_NONE, HalError

ROOT = Path(__file__).resolve().parents[1]
_channels = itertools.count()
RATED_MA = 3000            # 0x6075: 3 A rated -> 3 mA per unit of 0x6071 / 0x6078
MAX_CURRENT_PM = 1500      # 0x6073: 4.5 A


def _var(index, sub, name, dtype, access, default, pdo=False):
    v = ODVariable(name, index, sub)
    v.data_type, v.access_type, v.default, v.pdo_mappable = dtype, access, default, pdo
    return v


def _record(index, name, subs, array=False):
    r = (ODArray if array else ODRecord)(name, index)
    for s, (n, t, a, d) in enumerate(subs):
        r.add_member(_var(index, s, n, t, a, d))
    return r


def build_od(node_id: int, mappable_target: bool = True) -> ObjectDictionary:
    """The objects a CiA 402 torque drive has, power-on values as most drives ship them
    (0x1017 = 0: no heartbeat; mode 0)."""
    U8, U16, U32, I8, I16 = dt.UNSIGNED8, dt.UNSIGNED16, dt.UNSIGNED32, dt.INTEGER8, dt.INTEGER16
    od = ObjectDictionary()
    for v in (_var(0x1000, 0, "Device type", U32, "ro", 0x00020192), _var(0x1001, 0, "Error register", U8, "ro", 0),
              _var(0x1005, 0, "COB-ID SYNC", U32, "rw", 0x80), _var(0x1006, 0, "Cycle period", U32, "rw", 0),
              _var(0x1017, 0, "Producer heartbeat time", U16, "rw", 0),
              _var(0x6007, 0, "Abort connection option code", I16, "rw", 0),
              _var(0x603F, 0, "Error code", U16, "ro", 0),
              _var(0x6040, 0, "Controlword", U16, "rw", 0, True), _var(0x6041, 0, "Statusword", U16, "ro", 0x0250, True),
              _var(0x6060, 0, "Modes of operation", I8, "rw", 0), _var(0x6061, 0, "Modes display", I8, "ro", 0),
              _var(0x6071, 0, "Target torque", I16, "rw", 0, mappable_target),
              _var(0x6072, 0, "Max torque", U16, "rw", 2000), _var(0x6073, 0, "Max current", U16, "rw", MAX_CURRENT_PM),
              _var(0x6075, 0, "Motor rated current", U32, "rw", RATED_MA),
              _var(0x6076, 0, "Motor rated torque", U32, "rw", 18360),
              _var(0x6077, 0, "Torque actual", I16, "ro", 0, True), _var(0x6078, 0, "Current actual", I16, "ro", 0, True),
              _var(0x6502, 0, "Supported drive modes", U32, "ro", 0x208)):
        od.add_object(v)
    od.add_object(_record(0x1016, "Consumer heartbeat time", [("n", U8, "ro", 1), ("t1", U32, "rw", 0)], array=True))
    od.add_object(_record(0x1018, "Identity", [("n", U8, "ro", 4), ("Vendor-ID", U32, "ro", 0x000000FB),
                                               ("Product", U32, "ro", 0x1234), ("Revision", U32, "ro", 7),
                                               ("Serial", U32, "ro", 42)]))
    for comm, mp, cob, n in ((0x1400, 0x1600, 0x200, 5), (0x1800, 0x1A00, 0x180, 5)):
        od.add_object(_record(comm, f"PDO comm 0x{comm:X}", [("n", U8, "ro", n), ("COB-ID", U32, "rw", cob + node_id),
                                                            ("Type", U8, "rw", 255), ("Inhibit", U16, "rw", 0),
                                                            ("Reserved", U8, "rw", 0), ("Event timer", U16, "rw", 0)]))
        od.add_object(_record(mp, f"PDO map 0x{mp:X}", [("n", U8, "rw", 0)] + [(f"e{k}", U32, "rw", 0) for k in range(1, 9)]))
    return od


class LocalDrive:
    """A CiA 402 drive on canopen.LocalNode. Knobs: mode_refused (0x6061 stays 4),
    remap_to (0x1600:2 reads back this entry), refuse_target_mapping (0x6071 not
    mappable), mute_after (no TPDO1 after n SYNCs in operation enabled), fault_after
    (EMCY 0x4310 + fault after n SYNCs in operation enabled), remote (bit 9)."""

    def __init__(self, bus_kwargs: dict, node_id: int = 1, mode_refused: bool = False, remap_to: int | None = None,
                 refuse_target_mapping: bool = False, mute_after: int | None = None, fault_after: int | None = None,
                 remote: bool = True) -> None:
        self.node_id = node_id
        self.net = canopen.Network()
        self.net.connect(**bus_kwargs)
        self.node = canopen.LocalNode(node_id, build_od(node_id, mappable_target=not refuse_target_mapping))
        self.net.add_node(self.node)
        self.mode_refused, self.remap_to, self.mute_after, self.fault_after = mode_refused, remap_to, mute_after, fault_after
        self.remote = remote
        self.state = "SOD"
        self.cw = 0
        self.applied_pm = 0          # per mille of the rated current
        self.latched: bytes | None = None
        self.rpdos: list[tuple[int, int]] = []     # (controlword, target) applied at each SYNC
        self.syncs_enabled = 0
        self.lock = threading.Lock()
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        self.net.subscribe(0x80, self._on_sync)
        self.net.subscribe(0x200 + node_id, self._on_rpdo)
        self.node.nmt.state = "INITIALISING"          # boot-up message
        self.node.nmt.state = "PRE-OPERATIONAL"

    # -- objects ------------------------------------------------------------------------------
    def _u(self, index, sub=0):
        return self.node.sdo[index].raw if sub == 0 and not isinstance(self.node.object_dictionary[index], ODRecord) \
            else self.node.sdo[index][sub].raw

    def _on_read(self, index, subindex, od):
        if index == 0x6041:
            return self.statusword()
        if index == 0x6061:
            return 4 if self.mode_refused else self._u(0x6060)
        if index in (0x6077, 0x6078):
            return self.applied_pm
        if index == 0x1600 and subindex == 2 and self.remap_to is not None:
            return self.remap_to
        return None

    def _on_write(self, index, subindex, od, data):
        if index in (0x1600, 0x1A00) and subindex > 0:
            entry = struct.unpack("<I", data)[0]
            obj = entry >> 16
            if obj and (obj not in self.node.object_dictionary or not self.node.object_dictionary[obj].pdo_mappable):
                raise SdoAbortedError(0x06040041)            # object cannot be mapped to the PDO
        if index == 0x6040:
            self._controlword(struct.unpack("<H", data)[0])

    def statusword(self) -> int:
        sw = {"SOD": 0x0250, "RTSO": 0x0231, "SO": 0x0233, "OE": 0x0237, "FAULT": 0x0218}[self.state]
        return sw if self.remote else sw & ~0x0200

    def _controlword(self, cw: int) -> None:
        prev, self.cw = self.cw, cw
        st = self.state
        if st == "FAULT":
            if cw & 0x80 and not prev & 0x80:
                self.state = "SOD"
        elif cw & 0x02 == 0 or cw & 0x04 == 0:
            self.state = "SOD"
        elif cw & 0x0F == 0x06:
            self.state = "RTSO"
        elif cw & 0x0F == 0x07 and st in ("RTSO", "OE"):
            self.state = "SO"
        elif cw & 0x0F == 0x0F and st == "SO":
            self.state = "OE"

    def _entries(self, mapping):
        out = []
        for k in range(1, self._u(mapping, 0) + 1):
            e = self._u(mapping, k)
            i, bits = e >> 16, e & 0xFF
            signed = i not in (0x6040, 0x6041)
            out.append((i, {8: "b", 16: "h", 32: "i"}[bits] if signed else {8: "B", 16: "H", 32: "I"}[bits]))
        return out

    # -- PDO / SYNC (CiA 301 7.2.2: sync RPDO latched, applied at SYNC; TPDO type 1 sampled at SYNC) ----
    def _on_rpdo(self, can_id, data, timestamp):
        if self.node.nmt.state != "OPERATIONAL" or self._u(0x1400, 1) & (1 << 31):
            return
        ent = self._entries(0x1600)
        if len(data) != struct.calcsize("<" + "".join(c for _, c in ent)):
            self.node.emcy.send(0x8210, 0x11)
            return
        with self.lock:
            self.latched = bytes(data)

    def _on_sync(self, can_id, data, timestamp):
        if self.node.nmt.state != "OPERATIONAL":
            return
        with self.lock:
            latched, self.latched = self.latched, None
            if latched is not None:
                ent = self._entries(0x1600)
                vals = struct.unpack("<" + "".join(c for _, c in ent), latched)
                cw, target = 0, 0
                for (i, _), v in zip(ent, vals):
                    if i == 0x6040:
                        cw = v
                    elif i == 0x6071:
                        target = v
                self._controlword(cw)
                self.rpdos.append((cw, target))
                mode_ok = self._u(0x6060) == 10 and not self.mode_refused
                self.applied_pm = max(-MAX_CURRENT_PM, min(MAX_CURRENT_PM, target)) if self.state == "OE" and mode_ok else 0
            if self.state == "OE":
                self.syncs_enabled += 1
                if self.fault_after is not None and self.syncs_enabled > self.fault_after:
                    self.state, self.applied_pm, self.fault_after = "FAULT", 0, None
                    self.node.emcy.send(0x4310, 0x09)
                if self.mute_after is not None and self.syncs_enabled > self.mute_after:
                    return
            if self._u(0x1800, 1) & (1 << 31) or self._u(0x1800, 2) != 1:
                return
            ent = self._entries(0x1A00)
            vals = [self._on_read(i, 0, None) if i in (0x6041, 0x6077, 0x6078) else self._u(i) for i, _ in ent]
            payload = struct.pack("<" + "".join(c for _, c in ent), *vals)
        self.net.send_message(self._u(0x1800, 1) & 0x7FF, payload)

    def close(self) -> None:
        self.node.nmt.stop_heartbeat()
        self.net.disconnect()


@pytest.fixture
def drive_factory():
    made = []

    def make(**kw):
        ch = f"nctf-402-{next(_channels)}"
        d = LocalDrive({"interface": "virtual", "channel": ch}, **kw)
        made.append(d)
        return d, ch

    yield make
    for d in made:
        d.close()


def amp_cfg(channel, **kw):
    base = dict(interface="virtual", channel=channel, tpdo_deadline_s=0.2, step_timeout_s=1.0, sdo_timeout_s=1.0,
                watchdog_timeout_s=0.5, heartbeat_producer_s=0.05, heartbeat_max_age_s=2.0)
    base.update(kw)
    return AmplifierConfig(**base)


PERIOD_S = 0.1      # nominal: the watchdog check needs 2 periods < watchdog_timeout_s


def configured(channel, **kw):
    amp = Amplifier(amp_cfg(channel, **kw))
    amp.configure(PERIOD_S)
    return amp


def wait_for(cond, timeout_s=5.0, what="the drive"):
    end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.002)


def after_fault_frames_are_safe(rpdos):
    assert rpdos, "the driver must keep sending (zero current) after a fault"
    for cw, target in rpdos:
        assert target == 0, f"target {target} sent to a faulted drive"
        assert cw & 0x0F != 0x0F, f"controlword 0x{cw:02X} would enable a faulted drive"


# -- start-up ------------------------------------------------------------------------------------------------
def test_start_up_writes_and_checks_everything_and_accepts_0x1017_zero(drive_factory):
    drive, ch = drive_factory()
    assert drive.node.sdo[0x1017].raw == 0                      # power-on: no heartbeat at all
    threads0 = {t.ident for t in threading.enumerate()}
    amp = configured(ch, vendor_id=0xFB, product_code=0x1234)
    try:
        sdo = drive.node.sdo
        assert sdo[0x6060].raw == 10                                  # cyclic synchronous torque
        assert [sdo[0x1600][k].raw for k in range(0, 3)] == [2, 0x60400010, 0x60710010]
        assert [sdo[0x1A00][k].raw for k in range(0, 4)] == [3, 0x60410010, 0x60780010, 0x60770010]
        assert sdo[0x1400][1].raw == 0x201 and sdo[0x1400][2].raw == 1 and sdo[0x1800][2].raw == 1
        assert sdo[0x1400][5].raw == 500                              # RPDO event timer = watchdog 0.5 s
        assert sdo[0x6007].raw == 1
        assert sdo[0x1006].raw == 100_000                             # the loop period in us
        assert sdo[0x1017].raw == 50
        assert drive.node.nmt.state == "OPERATIONAL"
        rep = amp.report
        assert rep.target_a_per_lsb == pytest.approx(3e-3) and rep.current_limit_a == pytest.approx(4.5)
        assert rep.vendor_id == 0xFB and rep.serial_number == 42
        assert "bus load" in "\n".join(rep.lines())
        # the driver's canopen network is gone: no thread of its own (Notifier) is left for the loop
        left = [t.name for t in threading.enumerate() if t.ident not in threads0 and t.is_alive()
                and "Cyclic" not in t.name and "send" not in t.name.lower()]
        assert not left, left
    finally:
        amp.close()


def test_enable_and_current_round_trip_through_the_0x6071_0x6078_scaling(drive_factory):
    drive, ch = drive_factory()
    amp = configured(ch)
    try:
        amp.enable_sequence()
        assert drive.state == "OE"
        cws = [cw for cw, _ in drive.rpdos]
        dedup = [c for k, c in enumerate(cws) if k == 0 or cws[k - 1] != c]
        assert dedup == [f.CW_SHUTDOWN, f.CW_SWITCH_ON, f.CW_ENABLE_OPERATION]
        n0 = len(drive.rpdos)
        got = []
        for current_a in (1.5, -0.25, 0.1, 100.0, -100.0):
            assert amp.exchange(f.CW_ENABLE_OPERATION, current_a) == FAULT_NONE, amp.detail
            got.append(amp.actual_current_a)
        # per mille of 3 A: 1.5 A = 500; 0.1 A = 33 (3 mA resolution); clamped to 0x6073 = 4.5 A
        assert drive.rpdos[n0:] == [(0x0F, 500), (0x0F, -83), (0x0F, 33), (0x0F, 1500), (0x0F, -1500)]
        assert got == pytest.approx([1.5, -0.249, 0.099, 4.5, -4.5])
        assert f.sw_operation_enabled(amp.statusword)
    finally:
        amp.close()


def test_wrong_mapping_read_back_is_refused_naming_the_object(drive_factory):
    drive, ch = drive_factory(remap_to=0x60770010)     # the drive keeps 0x6077 where 0x6071 was written
    amp = Amplifier(amp_cfg(ch))
    with pytest.raises(HalError) as exc:
        amp.configure(PERIOD_S)
    msg = str(exc.value)
    assert "0x1600:02" in msg and "0x60710010" in msg and "0x60770010" in msg, msg
    assert drive.state in ("SOD", "RTSO") and drive.node.nmt.state != "OPERATIONAL"   # left disabled
    amp.close()


def test_unmappable_target_is_refused_naming_the_object(drive_factory):
    drive, ch = drive_factory(refuse_target_mapping=True)
    amp = Amplifier(amp_cfg(ch))
    with pytest.raises(HalError) as exc:
        amp.configure(PERIOD_S)
    msg = str(exc.value)
    assert "0x6071" in msg and "0x06040041" in msg, msg
    amp.close()


def test_vendor_object_the_drive_lacks_is_refused(drive_factory):
    drive, ch = drive_factory()
    amp = Amplifier(amp_cfg(ch, rpdo1_mapping=("0x6040", "0x2071"), target_a_per_lsb=1e-6))
    with pytest.raises(HalError) as exc:
        amp.configure(PERIOD_S)
    assert "0x2071" in str(exc.value) and "0x06020000" in str(exc.value)
    amp.close()


def test_drive_in_the_wrong_mode_is_refused(drive_factory):
    drive, ch = drive_factory(mode_refused=True)
    amp = Amplifier(amp_cfg(ch))
    with pytest.raises(HalError) as exc:
        amp.configure(PERIOD_S)
    msg = str(exc.value)
    assert "0x6061" in msg and "expected 10" in msg and "read 4" in msg, msg
    amp.close()


def test_identity_mismatch_is_refused(drive_factory):
    drive, ch = drive_factory()
    amp = Amplifier(amp_cfg(ch, vendor_id=0x9A))
    with pytest.raises(HalError) as exc:
        amp.configure(PERIOD_S)
    assert "0x1018:01" in str(exc.value) and "154" in str(exc.value) and "251" in str(exc.value)
    assert "[hw.amplifier] vendor_id" in str(exc.value)
    amp.close()


def test_no_drive_on_the_bus_is_refused_after_the_boot_timeout_not_a_hang():
    """A drive that is off, or on another node id, never answers: start-up gives up
    after boot_timeout_s with a HalError naming the object and the node id. (canopen
    counts MAX_RETRIES down to zero: set to 0, it retried forever.)"""
    cfg = amp_cfg(f"nctf-402-nobody-{next(_channels)}", node_id=5, sdo_timeout_s=0.1, boot_timeout_s=0.5)
    out: list = []

    def attempt():
        try:
            Amplifier(cfg).configure(PERIOD_S)
            out.append(None)
        except HalError as exc:
            out.append(exc)

    t = threading.Thread(target=attempt, daemon=True)
    t0 = time.monotonic()
    t.start()
    t.join(30.0)
    assert not t.is_alive(), "start-up against an empty bus did not return within 30 s"
    assert isinstance(out[0], HalError), out
    assert "0x1000" in str(out[0]) and "node id 5" in str(out[0]), str(out[0])
    assert time.monotonic() - t0 >= cfg.boot_timeout_s      # it did wait for a booting drive


def test_drive_without_remote_bit_is_refused(drive_factory):
    drive, ch = drive_factory(remote=False)
    amp = Amplifier(amp_cfg(ch))
    with pytest.raises(HalError) as exc:
        amp.configure(PERIOD_S)
    assert "bit 9" in str(exc.value) and "0x6041" in str(exc.value)
    amp.close()


def test_bus_load_above_the_limit_is_refused_with_the_numbers(drive_factory):
    drive, ch = drive_factory()
    amp = Amplifier(amp_cfg(ch, bitrate=125_000, max_bus_load=0.5))
    with pytest.raises(HalError) as exc:
        amp.configure(2e-3)            # 2 ms at 125 kbit/s: 263 bits + heartbeats = 2.1 ms > 1 ms
    msg = str(exc.value)
    assert "bus load" in msg and "125000 bit/s" in msg and "50 %" in msg and "TPDO1 (6 bytes, 115 bits)" in msg, msg
    amp.close()


# -- the tick ----------------------------------------------------------------------------------------------------
def test_emcy_fault_and_fault_statusword_then_only_zero_follows(drive_factory):
    drive, ch = drive_factory(fault_after=3)
    amp = configured(ch)
    try:
        amp.enable_sequence()
        codes = [amp.exchange(f.CW_ENABLE_OPERATION, 1.0) for _ in range(6)]
        # the SYNC that enabled it counts as its first in operation enabled
        assert FAULT_ACTUATOR in codes and codes[:2] == [FAULT_NONE] * 2
        assert amp.last_emcy_code == 0x4310
        n = len(drive.rpdos)
        for _ in range(5):
            assert amp.exchange(f.CW_ENABLE_OPERATION, 1.0) == FAULT_ACTUATOR
        wait_for(lambda: len(drive.rpdos) >= n + 5)
        after_fault_frames_are_safe(drive.rpdos[n:])
        assert amp.fault_reset() is True and drive.state in ("SOD", "RTSO")
    finally:
        amp.close()


def test_emcy_warning_is_not_a_fault(drive_factory):
    drive, ch = drive_factory()
    amp = configured(ch)
    try:
        amp.enable_sequence()
        drive.node.emcy.send(f.EMCY_ERROR_PASSIVE, 0x10)          # 0x8120: error passive = warning
        wait_for(lambda: amp.exchange(f.CW_ENABLE_OPERATION, 0.5) == FAULT_NONE and amp.warnings == 1, what="EMCY")
        assert amp.last_warning_code == 0x8120 and amp.last_emcy_code == -1
        drive.node.emcy.send(f.EMCY_OVER_CURRENT, 0x03)
        wait_for(lambda: amp.exchange(f.CW_ENABLE_OPERATION, 0.5) == FAULT_ACTUATOR, what="the EMCY fault")
        assert amp.last_emcy_code == 0x2310
    finally:
        amp.close()


def test_missing_tpdo1_is_a_fault(drive_factory):
    drive, ch = drive_factory(mute_after=2)
    amp = configured(ch, tpdo_deadline_s=0.05)
    try:
        amp.enable_sequence()
        codes = [amp.exchange(f.CW_ENABLE_OPERATION, 1.0) for _ in range(4)]
        assert codes[-1] == FAULT_ACTUATOR and "TPDO1 missing" in amp.detail
        assert f"tpdo_miss_tolerance = {amp.cfg.tpdo_miss_tolerance}" in amp.detail   # names the key that allowed them
        n = len(drive.rpdos)
        for _ in range(3):
            amp.exchange(f.CW_ENABLE_OPERATION, 1.0)
        wait_for(lambda: len(drive.rpdos) >= n + 3)
        after_fault_frames_are_safe(drive.rpdos[n:])
    finally:
        amp.close()


def test_stale_heartbeat_is_an_actuator_fault(drive_factory):
    drive, ch = drive_factory()
    amp = configured(ch, heartbeat_max_age_s=0.2)
    try:
        amp.enable_sequence()
        assert amp.exchange(f.CW_ENABLE_OPERATION, 0.2) == FAULT_NONE
        drive.node.nmt.stop_heartbeat()
        wait_for(lambda: amp.exchange(f.CW_ENABLE_OPERATION, 0.2) == FAULT_ACTUATOR, what="the heartbeat age fault")
        assert amp.detail == D_HB_AGE
        wait_for(lambda: drive.rpdos[-1] == (f.CW_SHUTDOWN, 0), what="zero current + shutdown")
        # the cause persists: a reset is refused, naming it (it once forgave the silence
        # and the next enable switched the amplifier on until the age fault came again)
        assert not amp.fault_reset()
        assert "no heartbeat from the drive for" in amp.reset_refusal and amp.detail == D_HB_AGE
        drive.node.nmt.start_heartbeat(50)                        # the drive produces it again
        wait_for(lambda: amp.fault_reset(), what="a reset accepted once the heartbeat is back")
        assert amp.reset_refusal == ""
    finally:
        amp.close()


def test_heartbeat_consumer_watchdog_is_configured_and_fed(drive_factory):
    drive, ch = drive_factory()
    amp = configured(ch, watchdog="heartbeat_consumer", master_node_id=0x7E, master_heartbeat_s=0.1,
                     watchdog_timeout_s=0.5)
    try:
        assert drive.node.sdo[0x1016][1].raw == (0x7E << 16) | 500 and drive.node.sdo[0x1400][5].raw == 0
        seen = []
        drive.net.subscribe(0x77E, lambda cid, data, ts: seen.append(bytes(data)))
        amp.enable_sequence()
        for _ in range(2):                     # period 0.1 s, heartbeat every 0.1 s: one per tick
            assert amp.exchange(f.CW_ENABLE_OPERATION, 0.0) == FAULT_NONE
        wait_for(lambda: len(seen) >= 2, what="the master heartbeat")
        assert seen[0] == bytes((f.HB_OPERATIONAL,))
    finally:
        amp.close()


def test_socketcand_without_server_is_a_clear_error():
    amp = Amplifier(AmplifierConfig(interface="socketcand", host="127.0.0.1", port=1))
    with pytest.raises(HalError) as exc:
        amp.open()
    assert "127.0.0.1:1" in str(exc.value) and "socketcand" in str(exc.value)


def test_hw_config_is_strict():
    from drivers.axis import make_hw_axis
    from hal.errors import ConfigError
    with pytest.raises(ConfigError) as exc:
        make_hw_axis({"amplifier": {"node": 2}})
    assert "node" in str(exc.value) and "node_id" in str(exc.value)


# -- the same drive in another process, over socketcand ------------------------------------------------------------
DRIVE_SCRIPT = r"""
import sys, time, json
sys.path.insert(0, {tests!r})
from test_drivers_amplifier import LocalDrive
d = LocalDrive({{"interface": "socketcand", "host": "127.0.0.1", "port": {port}, "channel": "can0"}}, node_id=2)
print("ready", flush=True)
for line in sys.stdin:
    if line.strip() == "state":
        print(json.dumps({{"state": d.state, "rpdos": d.rpdos[-3:], "mode": d.node.sdo[0x6060].raw}}), flush=True)
    else:
        break
d.close()
"""


def test_driver_against_the_localnode_drive_in_another_process_over_socketcand(tmp_path):
    emu = subprocess.Popen([sys.executable, "-m", "tools.cli", "emulate", "--can-port", "0", "--control-port", "0",
                            "--pty-link", ""], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    drive = None
    try:
        ready = json.loads(emu.stdout.readline())           # the emulator here is only the socketcand bus
        port = ready["can_port"]
        drive = subprocess.Popen([sys.executable, "-c", DRIVE_SCRIPT.format(tests=str(ROOT / "tests"), port=port)],
                                 cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True)
        assert drive.stdout.readline().strip() == "ready", drive.stderr.read()
        amp = Amplifier(AmplifierConfig(interface="socketcand", host="127.0.0.1", port=port, node_id=2,
                                        tpdo_deadline_s=0.2, step_timeout_s=2.0, sdo_timeout_s=1.0,
                                        watchdog_timeout_s=0.5, heartbeat_producer_s=0.05, heartbeat_max_age_s=2.0))
        amp.configure(PERIOD_S)
        try:
            amp.enable_sequence()
            assert amp.exchange(f.CW_ENABLE_OPERATION, 0.6) == FAULT_NONE, amp.detail
            assert amp.exchange(f.CW_ENABLE_OPERATION, 0.6) == FAULT_NONE, amp.detail
            assert amp.actual_current_a == pytest.approx(0.6)
            drive.stdin.write("state\n")
            drive.stdin.flush()
            st = json.loads(drive.stdout.readline())
            assert st["state"] == "OE" and st["mode"] == 10 and st["rpdos"][-1] == [0x0F, 200]
        finally:
            amp.close()
    finally:
        if drive is not None:
            try:
                drive.stdin.write("quit\n")
                drive.stdin.flush()
            except OSError:
                pass
            drive.wait(10)
        emu.terminate()
        emu.communicate(timeout=10)


def test_a_tcp_port_that_is_not_socketcand_is_refused_not_a_hang():
    """[hw.amplifier] port pointing at a server that accepts and says nothing (the
    emulator's control port next to the CAN port is one typo away): python-can would
    wait for '< hi >' forever; the probe refuses it naming host and port."""
    import socket as so
    srv = so.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)
    port = srv.getsockname()[1]
    try:
        amp = Amplifier(AmplifierConfig(interface="socketcand", host="127.0.0.1", port=port, channel="can0"))
        with pytest.raises(HalError) as exc:
            amp.open()
        assert "not a socketcand server" in str(exc.value) and str(port) in str(exc.value)
    finally:
        srv.close()
