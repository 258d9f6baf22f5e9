"""The real drivers (HwAxis via make_hw_axis) against the device emulator: the
FrictionStage plant behind a pty and a socketcand server, in-process and as an
`nctf emulate` subprocess. Each injected fault must end in its documented fault code."""

from __future__ import annotations

import json
import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from drivers.axis import make_hw_axis
from drivers import cia402_framing as f
from hal.errors import FAULT_ACTUATOR, FAULT_BEAM, FAULT_SENSOR, HalError
from hal.interfaces import ACTIVE, FAULT, INACTIVE
from sim_backend.emulator import Emulator, EmulatorConfig, EmulatorControl
from sim_backend.params import StageParams

ROOT = Path(__file__).resolve().parents[1]
PERIOD_S = 0.1          # nominal period handed to configure(): leaves room for generous timeouts


@pytest.fixture(autouse=True)
def fast_gil_switch():
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-4)     # the emulator thread shares this interpreter
    yield
    sys.setswitchinterval(old)


@pytest.fixture
def emu():
    cfg = EmulatorConfig(pty_link="", can_port=0, control_port=0, boot_delay_s=0.05)
    e = Emulator(cfg, StageParams()).start()
    yield e
    e.close()


def hw_section(pty_path, can_port, **amp):
    a = {"interface": "socketcand", "host": "127.0.0.1", "port": can_port, "channel": "can0",
         "tpdo_deadline_s": 0.05, "step_timeout_s": 2.0, "heartbeat_producer_s": 0.05, "heartbeat_max_age_s": 2.0,
         "watchdog_timeout_s": 0.25, "sdo_timeout_s": 1.0,
         "rpdo1_mapping": ["0x6040", "0x2071"], "tpdo1_mapping": ["0x6041", "0x2078"],
         "target_a_per_lsb": 1e-6, "actual_a_per_lsb": 1e-6}
    a.update(amp)
    return {"interferometer": {"port": pty_path, "frame_timeout_s": 0.05, "startup_timeout_s": 2.0},
            "amplifier": a}


@pytest.fixture
def axis(emu):
    ax = make_hw_axis(hw_section(emu.pty_path, emu.can_port))
    ax.configure(PERIOD_S)
    yield ax
    ax.close()


def run_ticks(ax, current_a, n, dt_s=0.002):
    x = None
    for _ in range(n):
        x = ax.read()
        ax.write(current_a)
        time.sleep(dt_s)
    return x


def run_for(ax, current_a, duration_s):
    """Ticks for a wall-clock duration (the plant runs in real time; ticks may be slow)."""
    end = time.monotonic() + duration_s
    x = None
    while time.monotonic() < end:
        x = ax.read()
        ax.write(current_a)
        time.sleep(0.002)
    return x


def test_configure_enable_and_the_stage_moves_the_right_way(emu, axis):
    assert axis.state == INACTIVE
    assert axis.interferometer.identity.startswith("NCTF-EMU")
    axis.enable()
    assert axis.state == ACTIVE
    x0 = run_ticks(axis, 0.0, 5)
    x1 = run_for(axis, +0.3, 0.1)       # Kf i = 1.84 N > static friction 0.42 N: ~0.7 mm
    assert axis.fault_code == 0, axis.fault_detail
    assert x1 - x0 > 1e-6
    st = emu.status()
    assert st["drive_state"] == "operation enabled"
    assert st["applied_current_a"] == pytest.approx(0.3)
    # the driver's position is the plant's, to the count (the plant moved on since)
    assert abs(st["position_m"] - axis.read()) < 2e-3
    v_up = st["velocity_m_per_s"]
    assert v_up > 0
    run_for(axis, -0.6, 0.2)
    assert emu.status()["velocity_m_per_s"] < 0
    assert axis.amplifier.actual_current_a == pytest.approx(-0.6)
    axis.disable()
    time.sleep(0.05)
    assert emu.status()["applied_current_a"] == 0.0


def test_beam_loss_is_a_beam_fault_and_reset_needs_the_beam(emu, axis):
    axis.enable()
    run_ticks(axis, 0.0, 3)
    assert emu.command("beam_lost 1") == "ok"
    x_good = axis.interferometer.position_m
    x = run_ticks(axis, 0.5, 3)
    assert axis.state == FAULT and axis.fault_code == FAULT_BEAM
    assert x == x_good
    wait_applied_zero(emu)
    assert axis.reset() is False
    emu.command("clear")
    assert axis.reset() is True and axis.state == INACTIVE
    assert axis.reset_note == ""                       # the table did not move meanwhile


def test_reset_says_when_the_position_changed_across_the_fault(emu, axis):
    """Not refused (pushing the table back by hand is the travel fault's remedy), but
    said: after a board restart every position limit would have moved with its zero."""
    axis.enable()
    run_ticks(axis, 0.0, 3)
    assert emu.command("beam_lost 1") == "ok"
    run_ticks(axis, 0.0, 3)
    assert axis.state == FAULT
    assert emu.command("set_position 0.005") == "ok"   # moved while faulted: 5 mm
    emu.command("clear")
    assert axis.reset() is True
    assert "changed by +5.0" in axis.reset_note and "mm across the fault" in axis.reset_note, axis.reset_note


def wait_applied_zero(emu, timeout_s=3.0):
    end = time.monotonic() + timeout_s
    while emu.status()["applied_current_a"] != 0.0:
        assert time.monotonic() < end, "the drive still applies a current after the fault"
        time.sleep(0.01)


def test_crc_corruption_is_a_sensor_fault(emu, axis):
    axis.enable()
    run_ticks(axis, 0.0, 3)
    emu.command("corrupt_crc 1")
    run_ticks(axis, 0.0, 2)
    assert axis.fault_code == FAULT_SENSOR and "crc" in axis.fault_detail
    wait_applied_zero(emu)


def test_amplifier_fault_is_an_actuator_fault_and_persists_until_cleared(emu, axis):
    axis.enable()
    run_ticks(axis, 0.3, 3)
    emu.command(f"amp_fault {f.EMCY_OVER_TEMPERATURE}")
    run_ticks(axis, 0.3, 3)
    assert axis.fault_code == FAULT_ACTUATOR
    assert axis.amplifier.last_emcy_code == f.EMCY_OVER_TEMPERATURE
    wait_applied_zero(emu)
    assert axis.reset() is False            # cause persists: the drive stays in fault
    emu.command("amp_fault 0")
    assert axis.reset() is True
    axis.enable()                           # an explicit enable brings it back
    run_ticks(axis, 0.3, 3)
    assert axis.fault_code == 0 and emu.status()["applied_current_a"] == pytest.approx(0.3)


def test_drive_that_stops_answering_is_an_actuator_fault(emu, axis):
    axis.enable()
    run_ticks(axis, 0.2, 3)
    emu.command("can_silent 1")
    run_ticks(axis, 0.2, 3)
    assert axis.fault_code == FAULT_ACTUATOR and "TPDO1" in axis.fault_detail


def test_rpdo_timeout_trips_the_drive_watchdog(emu, axis):
    axis.enable()
    run_ticks(axis, 0.5, 3)
    time.sleep(0.6)                          # > watchdog_timeout_s = 0.25 (0x1400:5): the host "hung"
    assert emu.status()["drive_state"] == "fault"
    assert emu.status()["applied_current_a"] == 0.0
    run_ticks(axis, 0.5, 2)
    assert axis.fault_code == FAULT_ACTUATOR
    assert axis.amplifier.last_emcy_code == f.EMCY_RPDO_TIMEOUT


def test_over_current_command_trips_the_drive(emu):
    ax = make_hw_axis(hw_section(emu.pty_path, emu.can_port, current_limit_a=20.0))
    ax.configure(PERIOD_S)
    # the driver clamps to the drive's own limit (0x6073 = 1000 per mille of 6 A) ...
    assert ax.amplifier.report.current_limit_a == pytest.approx(6.0)
    ax.close()
    with emu._lock:                          # ... so let the drive allow 12 A (0x6072/0x6073 = 2000 per mille)
        emu.drive.values[(0x6072, 0)] = emu.drive.values[(0x6073, 0)] = 2000
    ax = make_hw_axis(hw_section(emu.pty_path, emu.can_port, current_limit_a=20.0))
    ax.configure(PERIOD_S)
    try:
        assert ax.amplifier.report.current_limit_a == pytest.approx(12.0)
        ax.enable()
        run_ticks(ax, 8.0, 3)                # beyond overcurrent_trip_a = 6.5 A
        assert ax.fault_code == FAULT_ACTUATOR
        assert ax.amplifier.last_emcy_code == f.EMCY_OVER_CURRENT
    finally:
        ax.close()


def test_sensor_silence_is_a_sensor_fault_and_control_port_works(emu, axis):
    ctl = EmulatorControl("127.0.0.1", emu.control_port)
    try:
        assert ctl("sensor_silent 1") == "ok"
        assert ctl("nonsense").startswith("error")
        axis.read()
        assert axis.fault_code == FAULT_SENSOR and "timeout" in axis.fault_detail
        st = json.loads(ctl("status")[3:])
        assert st["faults"]["sensor_silent"] is True
    finally:
        ctl.close()


def beam_faulted_axis(emu):
    """A configured hw axis, enabled and put in fault by a beam loss whose cause is gone
    again: reset() then depends on the interferometer's answers only."""
    ax = make_hw_axis(hw_section(emu.pty_path, emu.can_port))
    ax.configure(PERIOD_S)
    ax.enable()
    run_ticks(ax, 0.0, 3)
    emu.command("beam_lost 1")
    run_ticks(ax, 0.0, 3)
    assert ax.state == FAULT and ax.fault_code == FAULT_BEAM
    emu.command("beam_lost 0")
    return ax


def test_a_board_slower_than_the_loops_frame_timeout_is_refused_at_reset_and_configure(emu):
    """The start-up requests wait startup_timeout_s (2 s here), the loop frame_timeout_s
    (50 ms here): a board that answers in 80 ms passes the first and faults every tick.
    reset and configure sample as the loop does and refuse it, naming the timeout."""
    ax = beam_faulted_axis(emu)
    try:
        emu.command("sensor_delay_s 0.08")
        assert ax.reset() is False and ax.state == FAULT
        assert "frame_timeout_s = 50000 us" in ax.fault_detail and "interferometer" in ax.fault_detail
        emu.command("clear")
        assert ax.reset() is True and ax.state == INACTIVE, ax.fault_detail
    finally:
        ax.close()
    emu.command("sensor_delay_s 0.08")
    time.sleep(0.3)          # the answers to the closed axis's last triggers arrive (and are flushed at open)
    ax = make_hw_axis(hw_section(emu.pty_path, emu.can_port))
    with pytest.raises(HalError) as exc:
        ax.configure(PERIOD_S)
    ax.close()
    assert "frame_timeout_s = 50000 us" in str(exc.value) and "first tick" in str(exc.value)


def test_reset_is_not_fooled_by_the_answers_to_the_loops_earlier_triggers(emu):
    """The loop triggers in fault too: a board answering 0.3 s late has a stream of
    answers in flight when reset runs. Taken for the answers to reset's own requests
    (one per trigger of the faulted loop, inside the 50 ms timeout), they passed the check, and
    the loop then closed on 0.3 s old positions (a review drove the emulated table into
    its end stop that way). reset waits for the line to go quiet first."""
    ax = beam_faulted_axis(emu)
    try:
        emu.command("sensor_delay_s 0.3")
        for _ in range(3):                           # before the fix: accepted 4 times in 5
            run_ticks(ax, 0.0, 40, dt_s=400e-6)      # the faulted loop's triggers (each waits up to 50 ms)
            assert ax.reset() is False and ax.state == FAULT
            assert "frame_timeout_s = 50000 us" in ax.fault_detail, ax.fault_detail
        emu.command("sensor_delay_s 1.5")            # the stream lasts 1.5 s, the status answer too (< 2 s)
        run_ticks(ax, 0.0, 40, dt_s=400e-6)
        assert ax.reset() is False and ax.state == FAULT
        emu.command("clear")
        time.sleep(1.6)                              # the last delayed answers arrive
        assert ax.reset() is True and ax.state == INACTIVE, ax.fault_detail
    finally:
        ax.close()


def test_configure_fails_naming_the_device_when_the_drive_is_faulted(emu):
    emu.command("amp_fault 0x3210")
    ax = make_hw_axis(hw_section(emu.pty_path, emu.can_port))
    with pytest.raises(HalError) as exc:
        ax.configure(PERIOD_S)
    msg = str(exc.value)
    assert "amplifier node 1" in msg and str(emu.can_port) in msg and "fault" in msg
    ax.close()


def test_nctf_emulate_subprocess_end_to_end(tmp_path):
    link = tmp_path / "ifm"
    cfg = tmp_path / "emu.toml"
    cfg.write_text((ROOT / "config" / "emulator.toml").read_text())
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "emulate", "--config", str(cfg),
                             "--can-port", "0", "--control-port", "0", "--pty-link", str(link)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line, proc.stderr.read()
        ready = json.loads(line)
        assert ready["event"] == "emulator_ready" and os.path.realpath(link) == ready["pty"]
        ax = make_hw_axis(hw_section(str(link), ready["can_port"]))
        ax.configure(PERIOD_S)
        try:
            ax.enable()
            x0 = run_ticks(ax, 0.0, 3)
            x1 = run_for(ax, 0.5, 0.1)
            assert ax.fault_code == 0, ax.fault_detail
            assert x1 - x0 > 1e-6
            ctl = EmulatorControl("127.0.0.1", ready["control_port"])
            ctl("amp_fault 0x2310")
            run_ticks(ax, 1.5, 3)
            assert ax.fault_code == FAULT_ACTUATOR
            ctl.close()
        finally:
            ax.close()
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert "emulator_stopped" in out
    assert not link.exists()


def test_socketcand_codec_matches_python_can():
    import can
    from can.interfaces.socketcand import socketcand as sc

    from sim_backend.socketcand_server import format_frame, parse_send

    msg = can.Message(arbitration_id=0x201, data=bytes([0x0F, 0x00, 0x40, 0x42, 0x0F, 0x00]), is_extended_id=False)
    ascii_send = sc.convert_can_message_to_ascii_message(msg)          # what python-can sends us
    assert parse_send(ascii_send.strip("<> ")) == (0x201, bytes(msg.data))
    tpdo = struct.pack("<Hih", 0x0237, 1_000_000, 123)
    out = format_frame(0x181, tpdo, 12.5).decode()
    assert out == "< frame 181 12.500000 370240420F007B00 >"
    back = sc.convert_ascii_message_to_can_message(out)                 # what python-can reads from us
    assert back.arbitration_id == 0x181 and not back.is_extended_id
    assert bytes(back.data) == tpdo


def test_nctf_drive_inspect_reads_and_changes_nothing(emu, tmp_path):
    """The technician's first command: identity, mode, mapping, scaling, state; no SDO
    download, no NMT command reaches the drive."""
    hw = tmp_path / "hw.toml"
    hw.write_text((ROOT / "config" / "hw-emulated.toml").read_text().replace("port = 29536", f"port = {emu.can_port}"))
    svc = tmp_path / "svc.toml"
    svc.write_text((ROOT / "config" / "emulated.toml").read_text().replace('hw_file = "hw-emulated.toml"',
                                                                          f'hw_file = "{hw}"'))
    end = time.monotonic() + 5
    while emu.status()["bootups"] < 1:          # booted: NMT pre-operational
        assert time.monotonic() < end
        time.sleep(0.01)
    before = emu.status()
    r = subprocess.run([sys.executable, "-m", "tools.cli", "drive", "inspect", "--config", str(svc), "--json"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["device_type"] == 0x00020192 and rep["vendor_id"] == 0x4E435446 and rep["serial_number"] == 1
    assert rep["device_name"].startswith("NCTF-EMU")
    assert [m["index"] for m in rep["rpdo1"]] == [0x6040, 0x6071] and rep["rpdo1_type"] == 255   # EDS power-on
    assert rep["rated_current_a"] == pytest.approx(6.0) and rep["statusword"] & 0x4F == 0x40
    after = emu.status()
    assert after["sdo_downloads"] == before["sdo_downloads"] == 0
    assert after["nmt_commands"] == before["nmt_commands"] and after["nmt_state"] == before["nmt_state"]
    text = subprocess.run([sys.executable, "-m", "tools.cli", "drive", "inspect", "--config", str(svc)],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert "identity: device type 0x00020192" in text.stdout and "RPDO1" in text.stdout, text.stderr
    # the overrides a technician tries first: the node id and the port (a regression of
    # with_overrides once refused every override of this table, which holds tuples)
    r = subprocess.run([sys.executable, "-m", "tools.cli", "drive", "inspect", "--config", str(svc), "--node-id", "1",
                        "--port", str(emu.can_port), "--json"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and json.loads(r.stdout)["vendor_id"] == 0x4E435446, r.stderr
    r = subprocess.run([sys.executable, "-m", "tools.cli", "drive", "inspect", "--config", str(svc), "--node-id", "5"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "node 5" in r.stderr and "0x1000" in r.stderr, r.stderr
    assert "must be a list" not in r.stderr


def test_the_board_on_raw_tcp_is_the_same_board_as_on_the_pty():
    """serial_tcp_port: the interferometer board also on raw TCP (what a serial device
    server's raw mode gives, pyserial's socket://). The driver, unchanged, runs the whole
    axis over it; the board answers on the link that spoke; a closed TCP link is a
    sensor fault within a tick or two that says the link closed, with zero current."""
    cfg = EmulatorConfig(pty_link="", can_port=0, control_port=0, boot_delay_s=0.05, serial_tcp_port=0)
    with Emulator(cfg, StageParams()) as e:
        url = e.endpoints()["serial_tcp"]
        assert url.startswith("socket://127.0.0.1:") and not url.endswith(":0")
        sec = hw_section(url, e.can_port)
        sec["interferometer"]["bad_frame_tolerance"] = 25
        ax = make_hw_axis(sec)
        ax.configure(PERIOD_S)
        try:
            assert ax.interferometer.identity.startswith("NCTF-EMU")
            ax.enable()
            x0 = run_ticks(ax, 0.0, 5)
            x1 = run_for(ax, +0.3, 0.1)
            assert ax.fault_code == 0, ax.fault_detail
            assert x1 - x0 > 1e-6                            # the right way, as on the pty
            assert abs(e.status()["position_m"] - ax.read()) < 2e-3
            # the pty still serves the same board while the TCP client is connected
            pty_ax = make_hw_axis(hw_section(e.pty_path, e.can_port))
            pty_ax.interferometer.open(PERIOD_S)
            assert pty_ax.interferometer.identify().startswith("NCTF-EMU")
            pty_ax.interferometer.close()
            # the device server goes away: the emulator drops its end of the link
            with e._lock:
                e._drop_serial_conn()
            for _ in range(3):
                ax.read()
                ax.write(0.0)
                if ax.fault_code:
                    break
            assert ax.fault_code == FAULT_SENSOR
            assert "closed" in ax.fault_detail, ax.fault_detail
            assert ax.state == FAULT
            wait_applied_zero(e)
        finally:
            ax.close()


def test_a_can_server_that_stops_reading_is_an_actuator_fault_not_a_hung_loop(emu, axis):
    """A socketcand gateway that hangs: it stops reading. The drive hears no SYNC, so
    the TPDO1 goes missing (actuator fault); the faulted axis keeps sending zero current
    each tick until the socket's buffer is full, and the send that no longer goes out
    whole is a lost transport ('stalled'). No tick blocks: before, sendall then held
    the loop forever (no fault reported, the front-end lost the core)."""
    axis.amplifier._tcp.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)   # fill it quickly
    for c in emu._can_clients:
        c.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    axis.enable()
    run_ticks(axis, 0.0, 3)
    assert emu.command("can_server_stall 1") == "ok"
    worst = 0.0
    for _ in range(500_000):
        t0 = time.monotonic()
        axis.read()
        axis.write(0.0)
        worst = max(worst, time.monotonic() - t0)
        if axis.lost_code:
            break
    assert axis.fault_code == FAULT_ACTUATOR and axis.state == FAULT, axis.fault_detail
    assert axis.lost_code == FAULT_ACTUATOR and "stalled" in axis.lost_detail, axis.lost_detail
    assert worst < 1.0, f"a tick took {worst:.3f} s"     # bounded by the TPDO1 deadline, not by the server
    t0 = time.monotonic()
    for _ in range(100):                                 # lost: nothing more is sent, nothing blocks
        axis.read()
        axis.write(0.0)
    assert time.monotonic() - t0 < 5.0


def test_devices_that_go_away_and_come_back_are_reopened_by_reset(tmp_path):
    """The device process dies (a USB adapter unplugged, a gateway rebooted): a fault with
    zero current; `reset` while they are gone is refused naming the link; once they are
    back at the same port and address, `reset` reopens both (the amplifier with the whole
    SDO start-up) and the axis regulates again. Before, reset raised termios.error out of
    the driver (an `internal` reply) and only a restart of the service helped."""
    link = tmp_path / "ifm"
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    can_port = s.getsockname()[1]
    s.close()

    def emulator():
        return Emulator(EmulatorConfig(pty_link=str(link), can_port=can_port, control_port=0, boot_delay_s=0.05),
                        StageParams()).start()

    first = emulator()
    ax = make_hw_axis(hw_section(str(link), can_port))
    ax.configure(PERIOD_S)
    try:
        ax.enable()
        run_ticks(ax, 0.0, 5)
        first.close()                                    # the devices go away
        run_ticks(ax, 0.2, 20)
        assert ax.state == FAULT and ax.lost_code != 0, ax.fault_detail
        assert ax.reset() is False
        assert "lost and is not back" in ax.fault_detail, ax.fault_detail
        second = emulator()                              # back, same port and link
        try:
            assert ax.reset() is True, ax.fault_detail
            assert ax.state == INACTIVE and ax.lost_code == 0
            ax.enable()
            x0 = run_ticks(ax, 0.0, 5)
            x1 = run_for(ax, +0.3, 0.1)
            assert ax.fault_code == 0, ax.fault_detail
            assert x1 - x0 > 1e-6                            # it regulates the new devices
            assert second.status()["drive_state"] == "operation enabled"
        finally:
            ax.close()
            second.close()
    finally:
        ax.close()


def test_nctf_drive_reset_clears_a_latched_fault_once_its_cause_is_gone(emu):
    """A drive that latched a fault while no service ran refuses every start-up
    ('the drive is in fault'); clear_fault (nctf drive reset) resets it by SDO, leaves it
    disabled, and does not clear a fault whose cause persists."""
    from drivers.amplifier import Amplifier
    from drivers.canopen_setup import clear_fault
    from drivers.config import hw_config

    cfg = hw_config(hw_section(emu.pty_path, emu.can_port)).amplifier
    assert emu.command("amp_fault 8976") == "ok"                  # 0x2310 over-current, cause persists
    end = time.monotonic() + 2.0                                    # through 'fault reaction active' (the
    while emu.status()["drive_state"] != "fault" and time.monotonic() < end:   # emulator thread shares the GIL)
        time.sleep(0.01)
    assert emu.status()["drive_state"] == "fault"
    amp = Amplifier(cfg)
    with pytest.raises(HalError) as ei:
        amp.configure(PERIOD_S)
    assert "in fault" in str(ei.value) and "nctf drive reset" in str(ei.value)
    before, code, after = clear_fault(cfg, amp.device, amp._open_bus(False))
    assert f.sw_fault(before) and code & 0xFFFF == 0x2310 and f.sw_fault(after)   # the cause persists
    assert emu.command("amp_fault 0") == "ok"
    before, code, after = clear_fault(cfg, amp.device, amp._open_bus(False))
    assert f.sw_fault(before) and not f.sw_fault(after)
    st = emu.status()
    assert st["drive_state"] != "operation enabled" and st["applied_current_a"] == 0.0   # left disabled
    amp.configure(PERIOD_S)                                          # and the start-up takes it now
    amp.close()


# -- the board's sample instants (sim_backend.devices.SyncGrid) ---------------------------------
def test_the_board_samples_on_the_masters_lattice_however_late_it_hears():
    """SYNCs sent at t0 + k T + 20 us, heard 0-350 us late (a third of them more than half
    a period late, which look early), now and then not at all: the lattice keeps the
    phase of the earliest (within 2 us), and a trigger heard up to 250 us after its
    SYNC is sampled at its own tick's instant, never the next one's. Before 2026-12-18
    the board took the nearest lattice instant within 150 us or else the moment it
    heard: a period off now and then, and `nctf design` refused the record."""
    from sim_backend.devices import SyncGrid
    import random
    rng = random.Random(3)
    T, t0 = 400e-6, 100.0
    g = SyncGrid()
    for k in range(2000):
        if rng.random() < 0.1:
            continue                                   # a skipped tick: no SYNC
        late = rng.uniform(0.0, 350e-6) if rng.random() < 0.6 else rng.uniform(0.0, 30e-6)
        g.note(t0 + k * T + 20e-6 + late, T)
    phase = (g.anchor_s - t0) % T
    assert phase == pytest.approx(20e-6, abs=2e-6)
    for k in range(2000, 2100):
        heard = t0 + k * T + rng.uniform(-60e-6, 250e-6)
        assert g.instant(heard) == pytest.approx(t0 + k * T + phase, abs=1e-9)
    # no SYNC for longer than RESTART_S: the moment of hearing (no lattice) ...
    quiet = t0 + 2100 * T + 2 * SyncGrid.RESTART_S
    assert g.instant(quiet) == quiet
    # ... and the next run's SYNCs start a lattice at their own phase
    t1 = quiet + 0.01 + 150e-6
    for k in range(200):
        g.note(t1 + k * T + rng.uniform(0.0, 20e-6), T)
    assert (g.anchor_s - t1) % T == pytest.approx(0.0, abs=2e-6) or (g.anchor_s - t1) % T == pytest.approx(T, abs=2e-6)
    assert SyncGrid().instant(5.0) == 5.0                # never a SYNC


def test_the_can_server_stamps_when_frames_arrived_not_when_it_read_them():
    """The emulator hears a SYNC late when it is descheduled; the kernel's receive stamp
    (SO_TIMESTAMPNS) of the last segment read says when it came. Frames sent 2 ms apart,
    read 50 ms later: rx_s is the last one's arrival, not the read."""
    from sim_backend.socketcand_server import SocketcandClient
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    c = socket.create_connection(srv.getsockname())
    c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)       # as python-can's tcp_tune
    s, _ = srv.accept()
    heard = []
    try:
        cl = SocketcandClient(s, "can0", lambda client, cob, data: heard.append((cob, client.rx_s)))
        assert c.recv(100) == b"< hi >"
        for msg in (b"< open can0 >", b"< rawmode >"):
            c.sendall(msg)
            time.sleep(0.01)
            cl.on_readable()
            assert c.recv(100) == b"< ok >"
        sent = []
        for _ in range(3):
            sent.append(time.monotonic())
            c.sendall(b"< send 080 0 >")
            time.sleep(0.002)
        time.sleep(0.05)
        read_at = time.monotonic()
        cl.on_readable()
        assert [cob for cob, _ in heard] == [0x080] * 3
        rx = heard[-1][1]
        if sys.platform.startswith("linux"):
            assert sent[-1] < rx < read_at - 0.03, (rx - sent[-1], read_at - rx)
        else:
            assert rx >= read_at
    finally:
        c.close()
        s.close()
        srv.close()


def test_the_plant_is_advanced_ahead_only_once_its_periods_current_is_known():
    """SyncGrid.lead: once the SYNC of slot k is in (its current latched until the next
    one), the plant's motion to the instant of slot k+1 is determined, and the emulator
    integrates it then, not when the next trigger comes. Not before that SYNC is heard,
    not after a SYNC heard late (its slot is not certain), never more than a period
    ahead, not without a lattice, and not for a master whose SYNCs do not keep 0x1006."""
    from sim_backend.devices import SyncGrid
    T, t0 = 400e-6, 50.0
    g = SyncGrid()
    assert g.lead(1.0) == 1.0                                   # never a SYNC
    for k in range(100):
        g.note(t0 + k * T + 15e-6, T)
    a = g.anchor_s
    assert (a - t0) % T == pytest.approx(15e-6, abs=1e-9)
    nxt = t0 + 100 * T + 15e-6                                  # slot 100's instant
    assert g.lead(t0 + 99 * T + 60e-6) == pytest.approx(nxt, abs=1e-9)    # SYNC 99 in: to slot 100
    late = t0 + 100 * T + 200e-6                                # slot 100's trigger came, its SYNC not yet
    assert g.lead(late) == late                                 # its current is not known: no lead
    g.note(t0 + 100 * T + 15e-6 + 30e-6, T)                     # SYNC 100, 30 us late
    assert g.lead(late + 10e-6) == pytest.approx(nxt + T, abs=1e-9)       # to slot 101
    g.note(t0 + 101 * T + 15e-6 + 250e-6, T)                    # SYNC 101 heard 250 us late
    now = t0 + 101 * T + 300e-6
    assert g.lead(now) == now                                   # 101's or 102's? no lead
    quiet = t0 + 102 * T + 2 * SyncGrid.RESTART_S
    assert g.lead(quiet) == quiet                               # the master stopped: no lattice
    fast = SyncGrid()                                           # 0x1006 = 100 ms, a SYNC every 2 ms
    for k in range(200):
        fast.note(t0 + k * 2e-3, 0.1)
    assert fast.lead(t0 + 199 * 2e-3 + 1e-4) == t0 + 199 * 2e-3 + 1e-4


def test_the_board_samples_the_plant_at_the_lattice_instant_whenever_it_was_integrated():
    """The board's count is the plant at the sample instant: the same count whether the
    plant was advanced ahead to the instant (the plant lead) or is behind it when the
    trigger is heard 90 us late (advanced to the instant, not to the moment of hearing,
    and left there: what follows the instant is not in the sample). The stage
    accelerating at ~0.5 m/s^2 at 4 mm/s; without noise."""
    from drivers.interferometer_framing import decode_count
    from sim_backend.devices import Faults, InterferometerBoard
    from sim_backend.plant import FrictionStage
    T, t0 = 400e-6, 10.0
    params = StageParams()
    counts = []
    for lead in (True, False):
        plant = FrictionStage(params, T, seed=0)
        plant.reset_state(0.0)
        plant.velocity_m_per_s = 4e-3
        plant.set_current(1.0)
        clock = {"t": t0}

        def sync(t, plant=plant, clock=clock):
            if t > clock["t"]:
                plant.advance(t - clock["t"])
                clock["t"] = t
            return clock["t"]

        out = []
        board = InterferometerBoard(plant, Faults(), "id", sync, lambda data, delay: out.append(data))
        board.referenced = True
        for k in range(64):
            board.note_sync(t0 + k * T + 20e-6, T)
        instant = t0 + 64 * T + 20e-6
        if lead:
            sync(board.grid.lead(t0 + 63 * T + 80e-6))          # ahead, as the emulator's loop does
            assert clock["t"] == pytest.approx(instant, abs=1e-12)
        board.on_bytes(b"P", instant + 90e-6)
        assert clock["t"] == pytest.approx(instant, abs=1e-12)  # not advanced past the instant
        counts.append(decode_count(out[-1])[1])
    ref = FrictionStage(params, T, seed=0)
    ref.reset_state(0.0)
    ref.velocity_m_per_s = 4e-3
    ref.set_current(1.0)
    ref.advance(64 * T + 20e-6)
    assert counts[0] == counts[1]
    assert abs(counts[0] - ref.count()) <= 1                    # one count: the sub-step partition


def test_the_plant_lead_is_switched_over_the_control_port(emu):
    """`plant_lead 0|1` (what `nctf bench drivers` compares); anything else is refused, naming it."""
    assert emu.plant_lead is True                                # the config's default
    assert emu.command("plant_lead 0") == "ok" and emu.plant_lead is False
    assert emu.command("plant_lead 1") == "ok" and emu.plant_lead is True
    assert emu.command("plant_lead yes") == "error plant_lead takes 0 or 1"
    assert emu.plant_lead is True
