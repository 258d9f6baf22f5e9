"""canopen's own master (RemoteNode, BaseNode402, its SDO client, NMT master and PDO
configuration) against the project's emulated drive (sim_backend.canopen_drive, the node
`nctf emulate` serves): SDO upload/download of 0x1000, 0x6041, 0x6060, 0x1017 (and a
segmented upload), NMT and boot-up, heartbeat per 0x1017, every CiA 402 state incl. QUICK
STOP ACTIVE and fault reset, EMCY 0x8210 for a short RPDO, the watchdog as configured
over SDO. In-process on python-can's virtual bus, and over socketcand against an
`nctf emulate` subprocess."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
import time
from pathlib import Path

import can
import canopen
import pytest
from canopen.profiles.p402 import BaseNode402

from sim_backend.canopen_drive import DriveOnBus
from sim_backend.emulator import EmulatorControl

ROOT = Path(__file__).resolve().parents[1]
EDS = str(ROOT / "config" / "eds" / "nctf-emu-vcm.eds")
_channels = itertools.count()


def wait_for(cond, timeout_s=5.0, what="the drive"):
    end = time.monotonic() + timeout_s
    while True:
        v = cond()
        if v:
            return v
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.005)


class Virtual:
    """The emulated drive on a virtual bus in this process; injects faults directly."""

    def __init__(self):
        ch = f"nctf-emu-{next(_channels)}"
        self.emu = DriveOnBus(can.Bus(interface="virtual", channel=ch), boot_delay_s=0.1)
        self.connect = {"interface": "virtual", "channel": ch}

    def inject(self, name, value):
        with self.emu.lock:
            setattr(self.emu.faults, name, value)

    def close(self):
        self.emu.close()


class Socketcand:
    """`nctf emulate` as a subprocess; the master connects through python-can's socketcand."""

    def __init__(self):
        self.proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "emulate", "--can-port", "0",
                                      "--control-port", "0", "--pty-link", ""], cwd=ROOT, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)
        ready = json.loads(self.proc.stdout.readline())
        self.ctl = EmulatorControl("127.0.0.1", ready["control_port"])
        self.connect = {"interface": "socketcand", "host": "127.0.0.1", "port": ready["can_port"], "channel": "can0"}

    def inject(self, name, value):
        assert self.ctl(f"{name} {int(value)}") == "ok"

    def close(self):
        self.ctl.close()
        self.proc.terminate()
        self.proc.communicate(timeout=10)


@pytest.fixture(params=["virtual", "socketcand"])
def target(request):
    t = Virtual() if request.param == "virtual" else Socketcand()
    net = canopen.Network()
    net.connect(**t.connect)
    node = BaseNode402(1, EDS)
    net.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 1.0
    yield t, net, node
    net.disconnect()
    t.close()


def test_sdo_upload_download_nmt_bootup_heartbeat(target):
    t, net, node = target
    node.nmt.wait_for_bootup(5)                # the emulator boots after boot_delay_s
    sdo = node.sdo
    assert sdo[0x1000].raw == 0x00020192
    assert sdo[0x1008].raw.startswith("NCTF-EMU")                     # segmented upload (> 4 bytes)
    assert sdo[0x6041].raw & 0x4F == 0x40                               # switch on disabled
    sdo[0x6060].raw = 10
    assert sdo[0x6060].raw == 10 and sdo[0x6061].raw == 10
    with pytest.raises(canopen.SdoAbortedError):
        sdo[0x6060].raw = 1                     # profile position: not in 0x6502
    assert sdo[0x1017].raw == 0                 # power-on default of the EDS: no heartbeat
    sdo[0x1017].raw = 20
    assert sdo[0x1017].raw == 20
    assert node.nmt.wait_for_heartbeat(2) == "PRE-OPERATIONAL"
    node.nmt.state = "OPERATIONAL"
    wait_for(lambda: node.nmt.wait_for_heartbeat(2) == "OPERATIONAL", what="OPERATIONAL heartbeat")
    node.nmt.state = "RESET"
    node.nmt.wait_for_bootup(5)                # boot-up again after the reset delay
    assert sdo[0x1017].raw == 0 and sdo[0x6060].raw == 0               # reset node: EDS defaults back


def setup_pdos(net, node):
    """canopen's own PDO configuration, written by SDO: RPDO1 = controlword (asynchronous),
    TPDO1 = statusword, sent at every SYNC."""
    node.nmt.wait_for_bootup(5)
    node.sdo[0x6060].raw = 10
    node.sdo[0x605A].raw = 6                   # quick stop option: stay in QUICK STOP ACTIVE
    node.rpdo.read()
    node.tpdo.read()
    node.rpdo[1].clear()
    node.rpdo[1].add_variable(0x6040)
    node.rpdo[1].trans_type = 255
    node.rpdo[1].enabled = True
    node.tpdo[1].clear()
    node.tpdo[1].add_variable(0x6041)
    node.tpdo[1].trans_type = 1
    node.tpdo[1].enabled = True
    node.rpdo.save()
    node.tpdo.save()
    node.setup_402_state_machine(read_pdos=False)
    node.nmt.state = "OPERATIONAL"
    net.sync.start(0.01)


def test_base_node_402_through_every_state_and_fault_reset(target):
    t, net, node = target
    setup_pdos(net, node)
    assert node.sdo[0x1A00][1].raw == 0x60410010 and node.sdo[0x1800][2].raw == 1
    try:
        wait_for(lambda: node.state == "SWITCH ON DISABLED", what="the first TPDO1")
        for state in ("READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED", "QUICK STOP ACTIVE",
                      "OPERATION ENABLED", "SWITCHED ON", "READY TO SWITCH ON", "SWITCH ON DISABLED"):
            node.state = state
            assert node.state == state
            assert node.statusword & 0x0200, "bit 9 remote"
        node.state = "OPERATION ENABLED"
        t.inject("amp_fault", 0x4310)
        wait_for(lambda: node.state == "FAULT", what="FAULT")
        errs = wait_for(lambda: [e for e in node.emcy.log if e.code == 0x4310], what="EMCY 0x4310")
        assert errs[0].register & 0x01
        t.inject("amp_fault", 0)
        node.state = "SWITCH ON DISABLED"       # controlword 0x80: fault reset (transition 15)
        assert node.state == "SWITCH ON DISABLED"
        node.state = "OPERATION ENABLED"
        assert node.state == "OPERATION ENABLED"
    finally:
        net.sync.stop()


def test_short_rpdo_is_emcy_0x8210_and_the_sdo_watchdog_trips(target):
    t, net, node = target
    setup_pdos(net, node)
    try:
        wait_for(lambda: node.state == "SWITCH ON DISABLED", what="the first TPDO1")
        net.send_message(0x201, b"\x06")       # RPDO1 is 2 bytes now: a 1-byte one is not processed
        wait_for(lambda: [e for e in node.emcy.log if e.code == 0x8210], what="EMCY 0x8210")
        node.state = "OPERATION ENABLED"
        # watchdog as configured over SDO: RPDO1 event timer 50 ms, reaction 0x6007 = 1 (fault)
        node.nmt.state = "PRE-OPERATIONAL"
        node.sdo[0x1400][5].raw = 50
        node.sdo[0x6007].raw = 1
        node.nmt.state = "OPERATIONAL"
        # leaving NMT operational disabled the drive; wait for a TPDO1 that says so (canopen
        # keeps the last statusword it received)
        wait_for(lambda: node.state == "SWITCH ON DISABLED", what="the disabled statusword")
        node.state = "OPERATION ENABLED"        # the controlword RPDOs arm the event timer ...
        wait_for(lambda: node.state == "FAULT", what="the RPDO watchdog")   # ... and then none come
        assert [e for e in node.emcy.log if e.code == 0x8250]
    finally:
        net.sync.stop()
