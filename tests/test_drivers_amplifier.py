"""Amplifier driver against python-can's virtual bus with a scripted CiA 402 drive:
the enable sequence, the cyclic exchange (units, clamp), EMCY, a fault statusword, a
missing TPDO1; after any fault the drive must only ever receive zero current with a
non-enabling controlword. Also HwAxis end to end over pty + virtual bus."""

from __future__ import annotations

import itertools
import sys
import threading

import can
import pytest

from drivers import cia402_framing as f
from drivers.amplifier import Amplifier
from drivers.axis import make_hw_axis
from drivers.config import AmplifierConfig
from hal.errors import FAULT_ACTUATOR, FAULT_NONE, HalError
from hal.interfaces import ACTIVE, FAULT, INACTIVE

try:
    from tests.test_drivers_interferometer import ScriptedBoard
except ImportError:   # tests/ is not a package: pytest puts it on sys.path
    from test_drivers_interferometer import ScriptedBoard

_channels = itertools.count()


@pytest.fixture(autouse=True)
def fast_gil_switch():
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-4)   # the scripted drive thread answers sooner
    yield
    sys.setswitchinterval(old)


class ScriptedDrive(threading.Thread):
    """A CiA 402 node on a virtual bus. Records every RPDO1 (controlword, uA).
    Knobs: heartbeat, refuse_enable, start_in_fault, fault_after (n RPDO1 in operation
    enabled, then EMCY + fault statusword), emcy (send EMCY with the fault), mute_after
    (stop answering TPDO1 after n RPDO1 in operation enabled)."""

    def __init__(self, channel, node=1, heartbeat=True, refuse_enable=False, start_in_fault=False,
                 fault_after=None, emcy=True, mute_after=None):
        super().__init__(daemon=True)
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.node = node
        self.heartbeat = heartbeat
        self.refuse_enable = refuse_enable
        self.fault_after = fault_after
        self.emcy = emcy
        self.mute_after = mute_after
        self.sw = 0x0208 if start_in_fault else 0x0240
        self.nmt = []
        self.rpdos = []            # (controlword, uA)
        self.enabled_rpdos = 0
        self.stop_flag = False
        self.fault_index = None    # index in self.rpdos where the drive went to fault

    def send(self, cob, data):
        self.bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))

    def run(self):
        import time
        state = f.HB_PRE_OPERATIONAL
        next_hb = 0.0
        while not self.stop_flag:
            if self.heartbeat and time.monotonic() >= next_hb:
                self.send(f.HEARTBEAT_BASE + self.node, bytes([state]))
                next_hb = time.monotonic() + 0.05
            msg = self.bus.recv(timeout=0.02)
            if msg is None:
                continue
            if msg.arbitration_id == f.NMT_ID:
                self.nmt.append(bytes(msg.data))
                if msg.data[0] == f.NMT_START:
                    state = f.HB_OPERATIONAL
                continue
            if msg.arbitration_id != f.RPDO1_BASE + self.node:
                continue
            cw, ua = f.unpack_rpdo1(msg.data)
            self.rpdos.append((cw, ua))
            fault = self.sw & 0x4F == 0x08
            was_enabled = self.sw & 0x6F == 0x27
            if not fault and not self.refuse_enable:
                if cw & 0x0F == 0x06:
                    self.sw = 0x0231
                elif cw & 0x0F == 0x07 and self.sw & 0x6F in (0x21, 0x27):
                    self.sw = 0x0233
                elif cw & 0x0F == 0x0F and self.sw & 0x6F in (0x23, 0x27):
                    self.sw = 0x0237
            elif fault and cw & 0x80:
                self.sw = 0x0240
            applied = ua if self.sw & 0x6F == 0x27 else 0
            if self.sw & 0x6F == 0x27 and was_enabled:
                self.enabled_rpdos += 1
                if self.fault_after is not None and self.enabled_rpdos > self.fault_after:
                    self.sw = 0x0208
                    applied = 0
                    self.fault_index = len(self.rpdos)
                    self.fault_after = None
                    if self.emcy:
                        self.send(f.EMCY_BASE + self.node, f.pack_emcy(f.EMCY_OVER_TEMPERATURE, 0x09))
                if self.mute_after is not None and self.enabled_rpdos > self.mute_after:
                    continue
            self.send(f.TPDO1_BASE + self.node, f.pack_tpdo1(self.sw, applied, 123))

    def close(self):
        self.stop_flag = True
        self.join(timeout=2)
        self.bus.shutdown()


@pytest.fixture
def drive_factory():
    made = []

    def make(**kw):
        ch = f"nctf-test-{next(_channels)}"
        d = ScriptedDrive(ch, **kw)
        d.start()
        made.append(d)
        return d, ch

    yield make
    for d in made:
        d.close()


def amp_cfg(channel, **kw):
    base = dict(interface="virtual", channel=channel, tpdo_deadline_s=0.2, step_timeout_s=1.0, heartbeat_timeout_s=1.0)
    base.update(kw)
    return AmplifierConfig(**base)


def started(channel, **kw):
    amp = Amplifier(amp_cfg(channel, **kw))
    amp.open()
    amp.start()
    return amp


def wait_for(cond, timeout_s=5.0):
    import time
    end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < end, "timed out waiting for the scripted drive"
        time.sleep(0.005)


def after_fault_frames_are_safe(rpdos):
    assert rpdos, "the driver must keep sending (zero current) after a fault"
    for cw, ua in rpdos:
        assert ua == 0, f"current {ua} uA sent to a faulted drive"
        assert cw & 0x0F != 0x0F, f"controlword 0x{cw:02X} would enable a faulted drive"


def test_enable_sequence_and_cyclic_current_in_microamps(drive_factory):
    drive, ch = drive_factory()
    amp = started(ch)
    try:
        assert drive.nmt[0] == bytes([f.NMT_START, 1])
        amp.enable_sequence()
        cws = [cw for cw, _ in drive.rpdos]
        # shutdown -> switch on -> enable operation, each once the previous was acknowledged
        dedup = [c for k, c in enumerate(cws) if k == 0 or cws[k - 1] != c]
        assert dedup == [f.CW_SHUTDOWN, f.CW_SWITCH_ON, f.CW_ENABLE_OPERATION]
        assert all(ua == 0 for _, ua in drive.rpdos)
        n0 = len(drive.rpdos)
        for current_a in (1.5, -0.25, 100.0, -100.0, 1e-6):
            assert amp.exchange(f.CW_ENABLE_OPERATION, current_a) == FAULT_NONE
        assert drive.rpdos[n0:] == [(0x0F, 1_500_000), (0x0F, -250_000), (0x0F, 6_000_000),
                                    (0x0F, -6_000_000), (0x0F, 1)]
        assert amp.actual_current_a == pytest.approx(1e-6)
        assert amp.coil_voltage_v == pytest.approx(1.23)
        assert f.sw_operation_enabled(amp.statusword)
    finally:
        amp.close()


def test_emcy_and_fault_statusword_fault_the_axis_and_only_zero_follows(drive_factory):
    drive, ch = drive_factory(fault_after=3)
    amp = started(ch)
    try:
        amp.enable_sequence()
        codes = [amp.exchange(f.CW_ENABLE_OPERATION, 2.0) for _ in range(4)]
        assert codes[:3] == [FAULT_NONE] * 3
        assert codes[3] == FAULT_ACTUATOR
        assert amp.last_emcy_code == f.EMCY_OVER_TEMPERATURE
        n = len(drive.rpdos)
        # the loop keeps calling with the law's current; the driver must send zeros
        for _ in range(5):
            assert amp.exchange(f.CW_ENABLE_OPERATION, 2.0) == FAULT_ACTUATOR
        amp.disable()
        wait_for(lambda: len(drive.rpdos) >= n + 6)
        after_fault_frames_are_safe(drive.rpdos[n:])
    finally:
        amp.close()


def test_fault_statusword_without_emcy_is_a_fault(drive_factory):
    drive, ch = drive_factory(fault_after=1, emcy=False)
    amp = started(ch)
    try:
        amp.enable_sequence()
        assert amp.exchange(f.CW_ENABLE_OPERATION, 0.5) == FAULT_NONE
        assert amp.exchange(f.CW_ENABLE_OPERATION, 0.5) == FAULT_ACTUATOR
        assert "fault" in amp.detail
    finally:
        amp.close()


def test_missing_tpdo1_is_a_fault(drive_factory):
    drive, ch = drive_factory(mute_after=2)
    amp = started(ch, tpdo_deadline_s=0.05)
    try:
        amp.enable_sequence()
        assert [amp.exchange(f.CW_ENABLE_OPERATION, 1.0) for _ in range(2)] == [FAULT_NONE] * 2
        assert amp.exchange(f.CW_ENABLE_OPERATION, 1.0) == FAULT_ACTUATOR
        assert "TPDO1" in amp.detail
        n = len(drive.rpdos)
        for _ in range(3):
            amp.exchange(f.CW_ENABLE_OPERATION, 1.0)
        wait_for(lambda: len(drive.rpdos) >= n + 3)
        after_fault_frames_are_safe(drive.rpdos[n:])
    finally:
        amp.close()


def test_missing_tpdo1_tolerance(drive_factory):
    drive, ch = drive_factory(mute_after=1)
    amp = started(ch, tpdo_deadline_s=0.02, tpdo_miss_tolerance=2)
    try:
        amp.enable_sequence()
        codes = [amp.exchange(f.CW_ENABLE_OPERATION, 1.0) for _ in range(4)]
        assert codes == [FAULT_NONE, FAULT_NONE, FAULT_NONE, FAULT_ACTUATOR]
    finally:
        amp.close()


def test_late_tpdo1_accepted_before_the_next_write_then_a_missing_one_faults(drive_factory):
    # the stage-PC policy: wait 0 s in the tick, check the answer at the next write()
    drive, ch = drive_factory(mute_after=2)
    amp = started(ch, tpdo_deadline_s=0.0, tpdo_accept_late=True)
    try:
        amp.enable_sequence()
        codes = []
        for _ in range(4):
            codes.append(amp.exchange(f.CW_ENABLE_OPERATION, 0.1))
            n = len(drive.rpdos)
            wait_for(lambda: len(drive.rpdos) >= n)
            import time
            time.sleep(0.05)           # the answer (if any) arrives between the ticks
        # ticks 1, 2 answered late (fine); tick 3 never answered -> fault seen at tick 4
        assert codes == [FAULT_NONE, FAULT_NONE, FAULT_NONE, FAULT_ACTUATOR]
        assert "TPDO1" in amp.detail
        assert drive.rpdos[-1] == (f.CW_SHUTDOWN, 0)     # tick 4 sent zero, not 0.1 A
    finally:
        amp.close()


def test_drive_in_fault_at_start_up_is_refused_with_its_statusword(drive_factory):
    drive, ch = drive_factory(start_in_fault=True)
    amp = Amplifier(amp_cfg(ch))
    amp.open()
    try:
        with pytest.raises(HalError) as exc:
            amp.start()
        msg = str(exc.value)
        assert "0x0208" in msg and "fault" in msg and ch in msg
    finally:
        amp.close()


def test_no_heartbeat_names_the_node_and_channel(drive_factory):
    drive, ch = drive_factory(heartbeat=False)
    amp = Amplifier(amp_cfg(ch, heartbeat_timeout_s=0.2))
    amp.open()
    try:
        with pytest.raises(HalError) as exc:
            amp.start()
        assert "heartbeat" in str(exc.value) and "node 1" in str(exc.value) and ch in str(exc.value)
    finally:
        amp.close()


def test_drive_that_will_not_enable_is_reported(drive_factory):
    drive, ch = drive_factory(refuse_enable=True)
    amp = started(ch, step_timeout_s=0.2)
    try:
        with pytest.raises(HalError) as exc:
            amp.enable_sequence()
        assert "0x06" in str(exc.value) and "switch on disabled" in str(exc.value)
    finally:
        amp.close()


def test_socketcand_without_server_is_a_clear_error():
    amp = Amplifier(AmplifierConfig(interface="socketcand", host="127.0.0.1", port=1))
    with pytest.raises(HalError) as exc:
        amp.open()
    assert "127.0.0.1:1" in str(exc.value) and "socketcand" in str(exc.value)


# -- HwAxis over pty + virtual bus --------------------------------------------------------------
@pytest.fixture
def hw(drive_factory):
    drive, ch = drive_factory(fault_after=5)
    board = ScriptedBoard([("good", k) for k in range(100)])
    board.start()
    axis = make_hw_axis({
        "interferometer": {"port": board.path, "frame_timeout_s": 0.1, "startup_timeout_s": 1.0},
        "amplifier": {"interface": "virtual", "channel": ch, "tpdo_deadline_s": 0.2, "step_timeout_s": 1.0,
                      "heartbeat_timeout_s": 1.0},
    })
    yield axis, drive, board
    axis.close()
    board.close()


def test_hw_axis_lifecycle_and_fault_latch(hw):
    axis, drive, board = hw
    axis.configure(period_s=1.0)
    assert axis.state == INACTIVE
    axis.write(3.0)                      # inactive: zero current, shutdown
    assert drive.rpdos[-1] == (f.CW_SHUTDOWN, 0)
    axis.enable()
    assert axis.state == ACTIVE
    positions = []
    for _ in range(5):
        positions.append(axis.read())
        axis.write(0.75)
        assert axis.fault_code == 0, axis.fault_detail
    assert positions == pytest.approx([k * 632.9914e-9 / 512 for k in range(5)])
    assert drive.rpdos[-1] == (0x0F, 750_000)
    axis.read()
    axis.write(0.75)                     # the drive faults on this one (EMCY over-temperature)
    assert axis.state == FAULT and axis.fault_code == FAULT_ACTUATOR
    n = len(drive.rpdos)
    for _ in range(4):
        axis.read()
        axis.write(0.75)
    axis.disable()
    wait_for(lambda: len(drive.rpdos) >= n + 5)
    after_fault_frames_are_safe(drive.rpdos[n:])
    assert axis.reset() is True          # the scripted drive clears on a fault reset
    assert axis.state == INACTIVE
    assert any(cw & 0x80 for cw, _ in drive.rpdos[n:])


def test_hw_axis_budget_check(hw):
    axis, _, _ = hw
    with pytest.raises(HalError) as exc:
        axis.configure(period_s=400e-6)  # 0.1 s + 0.2 s of timeouts cannot fit
    assert "period" in str(exc.value)


def test_hw_config_is_strict():
    from hal.errors import ConfigError
    with pytest.raises(ConfigError) as exc:
        make_hw_axis({"amplifier": {"node": 2}})
    assert "node" in str(exc.value) and "node_id" in str(exc.value)
