"""The drive's own watchdog, as the driver configures it over SDO, trips when the master
stops, over real sockets: `nctf emulate` (the emulated CiA 402 drive) in one process,
the project's amplifier driver ticking at 400 us in another. The driver process is
SIGKILLed (no finally, its TCP connection closes) or SIGSTOPped (a hung loop: the
connection stays open, nothing more is sent); the drive must go to fault (0x6007 = 1) or
switch on disabled (0x6007 = 2) with zero current, `watchdog_timeout_s` after the last
RPDO1 (event timer 0x1400:5) or master heartbeat (consumer 0x1016) it heard, and not
before. CiA 301 7.2.2.4 (RPDO event timer), 7.2.8.3.2 (heartbeat consumer); CiA 402
0x6007.

Timing: the emulator timestamps the trip and the last frame it heard (CLOCK_MONOTONIC,
shared by the processes). Early is a bug and is checked exactly (< 1 ms of float
rounding); late is bounded by SLACK_S: the emulator is one Python thread on a shared
2-vCPU VM that measured ms-scale wake-up delays (docs/benchmarks.md), so 25 ms."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from drivers.config import AmplifierConfig
from drivers import cia402_framing as f
from sim_backend.emulator import EmulatorControl

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT_S = 0.05
SLACK_S = 25e-3

DRIVER = r"""
import json, sys, time
sys.path.insert(0, {root!r})
from drivers.amplifier import Amplifier
from drivers.config import AmplifierConfig
from drivers.config import AmplifierConfig
from drivers import cia402_framing as f
cfg = AmplifierConfig(**json.loads(sys.argv[1]))
amp = Amplifier(cfg)
amp.configure(400e-6)
amp.enable_sequence()
print("enabled", flush=True)
t = time.perf_counter()
while True:
    t += 400e-6
    code = amp.exchange(f.CW_ENABLE_OPERATION, 0.5)
    if code:
        print("fault", amp.detail, flush=True)
        break
    rest = t - time.perf_counter()
    if rest > 0:
        time.sleep(rest)
    else:
        t = time.perf_counter()
"""


def emu_status(ctl) -> dict:
    ans = ctl("status")
    assert ans.startswith("ok "), ans
    return json.loads(ans[3:])


def wait_for(cond, timeout_s, what, poll_s=0.002):
    end = time.monotonic() + timeout_s
    while True:
        v = cond()
        if v:
            return v
        assert time.monotonic() < end, f"timed out after {timeout_s} s waiting for {what}"
        time.sleep(poll_s)


@pytest.fixture
def emulator():
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "emulate", "--config", str(ROOT / "config" / "emulator.toml"),
                             "--can-port", "0", "--control-port", "0", "--pty-link", ""], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ctl = None
    try:
        ready = json.loads(proc.stdout.readline())
        ctl = EmulatorControl("127.0.0.1", ready["control_port"], timeout_s=10)
        yield ready, ctl
    finally:
        if ctl is not None:
            ctl.close()
        proc.terminate()
        proc.communicate(timeout=10)


@pytest.mark.parametrize("watchdog,option,stop", [
    ("rpdo_event_timer", 1, signal.SIGKILL),
    ("heartbeat_consumer", 1, signal.SIGKILL),
    ("rpdo_event_timer", 2, signal.SIGSTOP),
    ("heartbeat_consumer", 2, signal.SIGSTOP),
])
def test_the_drive_disables_itself_when_the_master_stops(emulator, watchdog, option, stop):
    ready, ctl = emulator
    cfg = {"interface": "socketcand", "host": "127.0.0.1", "port": ready["can_port"], "channel": ready["channel"],
           "rpdo1_mapping": ["0x6040", "0x2071"], "tpdo1_mapping": ["0x6041", "0x2078"],
           "target_a_per_lsb": 1e-6, "actual_a_per_lsb": 1e-6, "watchdog": watchdog,
           "watchdog_timeout_s": TIMEOUT_S, "master_heartbeat_s": 0.01, "abort_connection_option": option,
           "tpdo_deadline_s": 0.0, "tpdo_accept_late": True, "tpdo_miss_tolerance": 100,
           "heartbeat_max_age_s": 2.0, "step_timeout_s": 1.0, "sdo_timeout_s": 1.0}
    drv = subprocess.Popen([sys.executable, "-c", DRIVER.format(root=str(ROOT)), json.dumps(cfg)], cwd=ROOT,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = drv.stdout.readline()
        assert line.strip() == "enabled", (line, drv.stderr.read() if drv.poll() is not None else "")
        st = wait_for(lambda: (s := emu_status(ctl))["applied_current_a"] == pytest.approx(0.5) and s, 10,
                      "0.5 A in the coil")
        assert st["drive_state"] == "operation enabled"
        if watchdog == "heartbeat_consumer":
            assert st["heartbeat_consumer"] == (AmplifierConfig().master_node_id << 16) | 50
            assert st["rpdo_event_timer_ms"] == 0
        else:
            assert st["rpdo_event_timer_ms"] == 50 and st["heartbeat_consumer"] == 0
        assert st["abort_connection_option"] == option
        n_trips = len(st["watchdog_trips"])
        os.kill(drv.pid, stop)
        t_stop = time.monotonic()
        final = "fault" if option == 1 else "switch on disabled"     # (via fault reaction active, 1 ms)
        st = wait_for(lambda: (s := emu_status(ctl))["drive_state"] == final and s, 5, "the drive's watchdog")
        assert st["applied_current_a"] == 0.0, st
        assert st["drive_state"] == ("fault" if option == 1 else "switch on disabled"), st
        code = f.EMCY_RPDO_TIMEOUT if watchdog == "rpdo_event_timer" else f.EMCY_HEARTBEAT
        trips = st["watchdog_trips"][n_trips:]
        assert trips and trips[0][0] == code, st["watchdog_trips"]
        assert code in st["emcy_sent"]
        _, t_trip, t_last = trips[0]
        waited_s = t_trip - t_last
        assert waited_s >= TIMEOUT_S - 1e-3, f"tripped {waited_s * 1e3:.1f} ms after the last frame: early"
        assert waited_s <= TIMEOUT_S + SLACK_S, f"tripped {waited_s * 1e3:.1f} ms after the last frame"
        assert t_trip - t_stop <= TIMEOUT_S + SLACK_S, f"tripped {(t_trip - t_stop) * 1e3:.1f} ms after the stop"
        print(f"\n{watchdog}, 0x6007 = {option}, {signal.Signals(stop).name}: tripped {waited_s * 1e3:.1f} ms after "
              f"the last frame heard, {(t_trip - t_stop) * 1e3:.1f} ms after the signal")
        # nothing re-enables it: still off a while later
        time.sleep(0.1)
        st = emu_status(ctl)
        assert st["applied_current_a"] == 0.0 and st["drive_state"] != "operation enabled", st
    finally:
        if drv.poll() is None:
            drv.kill()
        drv.wait(10)
