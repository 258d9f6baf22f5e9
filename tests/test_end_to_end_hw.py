"""End to end without hardware, as separate processes (issue 4): `nctf emulate` (the
friction plant of eq. 1 behind an interferometer on a pty and a CiA 402 drive on a
socketcand server) and `nctf serve` on the `hw` backend (the real drivers) against it,
driven over ZeroMQ: enable, a 1 mm step that settles, then a beam loss and an amplifier
fault injected in the emulator, each disabling the service and reported, `reset` once
the cause is gone, enable again; SIGTERM leaves the drive disabled with zero current.
No timing assertions: generous timeouts, waits on conditions (status polls)."""

from __future__ import annotations

import json
import os
import re
import select
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq

from controller.loop.recorder import FLAG_ACTIVE, FLAG_OVERRUN
from controller.service.client import Client, ServiceError
from drivers import cia402_framing as f
from hal.errors import FAULT_ACTUATOR, FAULT_BEAM
from sim_backend.emulator import EmulatorControl

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config"
NCTF = [sys.executable, "-m", "tools.cli"]
PERIOD_S = 400e-6
STEP_M = 1e-3
SETTLE_BAND_M = 100e-9           # the paper's settling band (Fig. 6 / Table 2: ts to 100 nm)
FLAG_FAULT = 1 << 1


# -- per-test configs -------------------------------------------------------------------------------

def starved_of_cpu(st: dict) -> bool:
    """The sensor faults a starved emulator gives (no device error): frames late beyond
    the driver's tolerance, or positions missing (stale frames and overruns) for longer
    than max_stall_s (controller/loop/tick.py)."""
    return st["fault"] == "sensor" and ("no frame within the timeout" in st["fault_detail"]
                                        or "no position measurement for longer than max_stall_s" in st["fault_detail"])

def sub_once(pattern: str, repl: str, text: str) -> str:
    out, n = re.subn(pattern, repl, text, count=1, flags=re.M)
    assert n == 1, f"config template changed: {pattern!r} not found"
    return out


def write_configs(tmp_path: Path) -> tuple[Path, Path]:
    """Copies of config/emulator.toml (free ports, pty link in tmp_path) and of
    config/emulated.toml + hw-emulated.toml (pointing at that link; the CAN port is
    filled in once the emulator says which one it bound)."""
    link = tmp_path / "interferometer"
    emu = (CONFIG / "emulator.toml").read_text()
    emu = sub_once(r'^pty_link = ".*?"', f'pty_link = "{link}"', emu)
    emu = sub_once(r"^can_port = \d+", "can_port = 0", emu)
    emu = sub_once(r"^control_port = \d+", "control_port = 0", emu)
    emu = sub_once(r"^serial_tcp_port = -?\d+", "serial_tcp_port = 0", emu)   # the board on TCP too
    emu_toml = tmp_path / "emulator.toml"
    emu_toml.write_text(emu)
    return emu_toml, link


def write_service_config(tmp_path: Path, link: Path | str, can_port: int) -> Path:
    hw = (CONFIG / "hw-emulated.toml").read_text()
    hw = sub_once(r'^port = "/tmp/nctf-interferometer"', f'port = "{link}"', hw)
    hw = sub_once(r"^port = 29536", f"port = {can_port}", hw)
    # the devices' stall tolerance, also for load only: 100 ticks = 40 ms (the deployment
    # file's 25 tripped a sensor fault under a CPU hog). Beam loss, EMCY and an amplifier
    # fault are never tolerated, so the fault tests below are unaffected.
    hw = sub_once(r"^bad_frame_tolerance = \d+", "bad_frame_tolerance = 100", hw)
    hw = sub_once(r"^tpdo_miss_tolerance = \d+", "tpdo_miss_tolerance = 100", hw)
    hw_toml = tmp_path / "hw.toml"
    hw_toml.write_text(hw)
    svc = (CONFIG / "emulated.toml").read_text()
    svc = sub_once(r'^hw_file = ".*?"', f'hw_file = "{hw_toml}"', svc)
    # the other relative paths must still point into config/
    svc = sub_once(r'^design = "(.*?)"', lambda m: f'design = "{CONFIG / m.group(1)}"', svc)  # type: ignore[arg-type]
    svc = sub_once(r'^controllers = "(.*?)"', lambda m: f'controllers = "{CONFIG / m.group(1)}"', svc)  # type: ignore[arg-type]
    svc = sub_once(r'^command = ".*?"', 'command = "tcp://127.0.0.1:*"', svc)
    svc = sub_once(r'^telemetry = ".*?"', 'telemetry = "tcp://127.0.0.1:*"', svc)
    # These tests are about behaviour (settling, faults, reset, the drive's own watchdog),
    # not about how this machine schedules two processes: on a shared 2-core machine the
    # emulator and the service stall for ms now and then (issue 9: 41 overruns in a run
    # with another job on the second core faulted the service). So the overrun policy is
    # switched off here, explicitly; the overrun fault is tested deterministically on the
    # virtual clock (tests/test_supervisor.py).
    svc = sub_once(r"^(overrun_fault_count = )", r"overrun_fault = false\n\1", svc)
    svc_toml = tmp_path / "emulated.toml"
    svc_toml.write_text(svc)
    return svc_toml


# -- processes --------------------------------------------------------------------------------------------
def read_json_line(proc: subprocess.Popen, timeout_s: float) -> dict:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        r, _, _ = select.select([proc.stdout], [], [], 0.2)
        if r:
            line = proc.stdout.readline()
            if line:
                return json.loads(line)
        if proc.poll() is not None:
            raise AssertionError(f"emulator exited {proc.returncode}: {proc.stderr.read()}")
    raise AssertionError("no emulator_ready line")


class LogFile:
    def __init__(self, path: Path) -> None:
        self.path = path

    def events(self) -> list[dict]:
        if not self.path.exists():
            return []
        out = []
        for ln in self.path.read_text().splitlines():
            try:
                out.append(json.loads(ln))
            except json.JSONDecodeError:
                pass                    # a line being written right now
        return out

    def find(self, name: str) -> dict | None:
        evs = [e for e in self.events() if e.get("event") == name]
        return evs[-1] if evs else None


class Collector(threading.Thread):
    """Every tlm and evt message, from its own SUB socket in its own thread."""

    def __init__(self, ctx: zmq.Context, endpoint: str) -> None:
        super().__init__(daemon=True)
        self.sub = ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.RCVHWM, 1_000_000)
        self.sub.setsockopt(zmq.LINGER, 0)
        for t in (b"tlm", b"evt"):
            self.sub.setsockopt(zmq.SUBSCRIBE, t)
        self.sub.connect(endpoint)
        self.tlm: list[dict] = []
        self.evt: list[dict] = []
        self.stop_flag = threading.Event()
        self.lock = threading.Lock()

    def run(self) -> None:
        sub = self.sub
        while not self.stop_flag.is_set():
            if not sub.poll(100):
                continue
            while True:
                try:
                    topic, payload = sub.recv_multipart(zmq.NOBLOCK)
                except zmq.Again:
                    break
                m = msgpack.unpackb(payload)
                with self.lock:
                    (self.tlm if topic == b"tlm" else self.evt).append(m)
        sub.close(0)

    def trace(self) -> dict[str, np.ndarray]:
        with self.lock:
            tlm = list(self.tlm)
        return {n: np.concatenate([np.frombuffer(b[n], b["dtypes"][n]) for b in tlm])
                for n in ("k", "x", "xr", "i", "flags")}

    def events(self) -> list[dict]:
        with self.lock:
            return list(self.evt)

    def last_k(self) -> int:
        with self.lock:
            if not self.tlm:
                return -1
            b = self.tlm[-1]
        return int(np.frombuffer(b["k"], b["dtypes"]["k"])[-1])


def wait_for(cond, timeout_s: float, what: str, poll_s: float = 0.02):
    end = time.monotonic() + timeout_s
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)


def brief(st: dict) -> dict:
    """The status fields worth reading in a failure message."""
    keys = ("state", "axis_state", "fault", "fault_detail", "x", "xr", "e", "i", "tick", "overruns",
            "skipped_ticks", "late_max_s", "compute_max_s", "rt")
    return {k: st.get(k) for k in keys}


def emu_status(ctl: EmulatorControl) -> dict:
    ans = ctl("status")
    assert ans.startswith("ok "), ans
    return json.loads(ans[3:])


@pytest.fixture
def stack(tmp_path, request):
    """The emulator and the service as subprocesses; both always killed at the end.
    The interferometer over the pty, or (indirect parameter "tcp") over the board's raw
    TCP link (port = "socket://...")."""
    over_tcp = getattr(request, "param", "pty") == "tcp"
    emu_toml, link = write_configs(tmp_path)
    procs: list[subprocess.Popen] = []
    ctx = zmq.Context()
    ctl = None
    try:
        emu = subprocess.Popen(NCTF + ["emulate", "--config", str(emu_toml)], cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
        procs.append(emu)
        ready = read_json_line(emu, 30)
        assert ready["event"] == "emulator_ready" and ready["pty_link"] == str(link), ready
        ctl = EmulatorControl("127.0.0.1", ready["control_port"], timeout_s=10)
        svc_toml = write_service_config(tmp_path, ready["serial_tcp"] if over_tcp else link, ready["can_port"])
        log = LogFile(tmp_path / "serve.log")
        svc = subprocess.Popen(NCTF + ["serve", "--config", str(svc_toml), "--log-file", str(log.path)], cwd=ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        procs.append(svc)

        def listening():
            if svc.poll() is not None:
                raise AssertionError(f"serve exited {svc.returncode}: {svc.stderr.read().decode()[-3000:]}")
            return log.find("listening")
        ev = wait_for(listening, 60, "the service's 'listening' log line", poll_s=0.05)
        yield {"emu": emu, "svc": svc, "ctl": ctl, "log": log, "ctx": ctx, "command": ev["command"],
               "telemetry": ev["telemetry"], "link": link, "ready": ready}
    finally:
        if ctl is not None:
            ctl.close()
        for p in reversed(procs):
            if p.poll() is None:
                p.kill()
            p.wait(10)
        ctx.destroy(0)


def test_step_settles_faults_disable_and_reset_brings_it_back(stack):
    ctl, log = stack["ctl"], stack["log"]
    svc_proc, emu_proc = stack["svc"], stack["emu"]
    col = Collector(stack["ctx"], stack["telemetry"])
    col.start()
    c = Client(stack["command"], stack["telemetry"], timeout_s=10, ctx=stack["ctx"])
    try:
        st = c.status()
        assert st["backend"] == "hw" and st["state"] == "inactive", brief(st)
        wait_for(lambda: col.last_k() >= 0, 20, "the first telemetry batch")   # subscription live

        # -- enable, 1 mm step through the real drivers; it settles ---------------------------------
        # On the shared 2-vCPU CI machine the emulator process (or the kernel worker its
        # pty's bytes wait for, docs/devices.md) is starved now and then for longer than
        # the frame tolerance (100 frames, 40 ms), in about 1 run of 8 with a CPU hog; the
        # service's answer, a sensor fault with zero current, is the right one. Then the
        # table goes back to the start and the step is repeated (as test_design_rt repeats
        # a design after a stall); any other fault fails at once.
        for attempt in range(3):
            c.enable()
            rep = c.step(STEP_M)
            k_step = rep["k0"]
            k_end = k_step + int(3.0 / PERIOD_S)                   # 3 s of loop time after the step
            wait_for(lambda: col.last_k() >= k_end or c.status()["state"] != "active", 30,
                     "3 s of loop time after the step", poll_s=0.1)
            st = c.status()
            starved = starved_of_cpu(st)
            if not starved or attempt == 2:
                break
            assert ctl("set_position 0.0") == "ok"
            time.sleep(0.2)
            c.reset()
        assert st["state"] == "active" and st["fault"] == "none", brief(st)
        tr = col.trace()
        k, x, xr, fl = tr["k"], tr["x"], tr["xr"], tr["flags"]
        after = (k >= k_step) & (k <= k_end)
        assert np.all(fl[after] & FLAG_ACTIVE) and not np.any(fl[after] & FLAG_FAULT)
        assert np.all(xr[after] == STEP_M)                     # the paper's step reference
        err = np.abs(x[after] - STEP_M)
        # it moved the right way and by the right amount (a sign or scale error fails here)
        assert np.max(x[after]) > 0.9 * STEP_M
        # settled: the last 0.5 s of the window inside +-100 nm of the target
        tail = err[k[after] >= k_end - int(0.5 / PERIOD_S)]
        assert tail.size > 0.5 * 0.5 / PERIOD_S               # ticks ran (overruns may skip a few)
        assert np.max(tail) < SETTLE_BAND_M, f"max |x - 1 mm| in the last 0.5 s: {np.max(tail) * 1e9:.1f} nm"
        outside = np.nonzero(err >= SETTLE_BAND_M)[0]
        ts_s = (k[after][outside[-1] + 1] - k_step) * PERIOD_S if outside.size else 0.0
        print(f"\n1 mm step over the emulated transports: ts(100 nm) = {ts_s * 1e3:.1f} ms, "
              f"max |e| in the last 0.5 s = {np.max(tail) * 1e9:.1f} nm, "
              f"overruns so far = {st['overruns']} (skipped {st['skipped_ticks']})")

        # -- beam loss: the service disables and reports 'beam' ----------------------------------------
        k_before_beam = c.status()["tick"]          # (a repeated step left an earlier fault in the trace)
        assert ctl("beam_lost 1") == "ok"
        st = wait_for(lambda: (s := c.status())["state"] == "fault" and s, 10, "the beam fault")
        assert st["fault"] == "beam" and st["axis_state"] == "fault" and st["i"] == 0.0, brief(st)
        k_now = st["tick"]
        wait_for(lambda: col.last_k() >= k_now + 100, 10, "telemetry after the beam fault")
        tr = col.trace()
        faulted = np.nonzero(((tr["flags"] & FLAG_FAULT) != 0) & (tr["k"] >= k_before_beam))[0]
        assert faulted.size, "no tick carries the fault flag"
        k_fault = int(tr["k"][faulted[0]])
        later = tr["k"] >= k_fault
        assert np.all(tr["i"][later] == 0.0)                    # zero current from the fault tick on
        assert np.all(tr["flags"][later] & FLAG_FAULT) and not np.any(tr["flags"][later] & FLAG_ACTIVE)
        assert np.all((tr["flags"][later] >> 8) & 0xFF == FAULT_BEAM)
        assert tr["i"][faulted[0] - 1] != 0.0                   # it was regulating just before
        evs = wait_for(lambda: [e for e in col.events() if e["kind"] == "fault"], 10, "the fault event")
        assert evs[-1]["fault"] == "beam", evs
        # the cause persists: reset is refused, enable is refused
        with pytest.raises(ServiceError) as ei:
            c.reset()
        assert ei.value.code == "wrong_state"
        with pytest.raises(ServiceError) as ei:
            c.enable()
        assert ei.value.code == "wrong_state"
        # beam back: reset, enable, it regulates again
        assert ctl("beam_lost 0") == "ok"
        c.reset()
        st = c.status()
        assert st["state"] == "inactive" and st["fault"] == "none" and st["axis_state"] == "inactive", brief(st)
        for attempt in range(3):                   # the same starvation as at the step (above)
            c.enable()
            k_en = c.status()["tick"]
            wait_for(lambda: col.last_k() >= k_en + int(0.5 / PERIOD_S) or c.status()["state"] != "active", 10,
                     "0.5 s after re-enabling")
            st = c.status()
            starved = starved_of_cpu(st)
            if not starved or attempt == 2:
                break
            time.sleep(0.2)
            c.reset()
        assert st["state"] == "active" and st["fault"] == "none" and abs(st["e"]) < 1e-6, brief(st)
        assert emu_status(ctl)["drive_state"] == "operation enabled"

        # -- amplifier fault: the service disables and reports 'actuator' --------------------------------
        n_fault_evt = len([e for e in col.events() if e["kind"] == "fault"])
        assert ctl(f"amp_fault {f.EMCY_OVER_TEMPERATURE:#x}") == "ok"
        # the fault shows in the drive's TPDO1/EMCY, heard in write() after this tick's RPDO1 was
        # sent (the faulted drive ignores it): the current is zero from the next tick on
        st = wait_for(lambda: (s := c.status())["state"] == "fault" and s["i"] == 0.0 and s, 10, "the actuator fault")
        assert st["fault"] == "actuator" and st["axis_state"] == "fault", brief(st)
        evs = wait_for(lambda: [e for e in col.events() if e["kind"] == "fault"][n_fault_evt:], 10,
                       "the actuator fault event")
        assert evs[0]["fault"] == "actuator", evs
        # the drive hears the driver's zero current with controlword shutdown, tick after tick
        rpdo0 = emu_status(ctl)["rpdo_count"]
        es = wait_for(lambda: (s := emu_status(ctl))["rpdo_count"] >= rpdo0 + 50 and s, 10,
                      "RPDO1s after the fault")
        assert es["drive_state"] == "fault" and es["fault_code"] == f.EMCY_OVER_TEMPERATURE, es
        assert es["last_rpdo_controlword"] == f.CW_SHUTDOWN and es["last_rpdo_current_a"] == 0.0, es
        assert es["applied_current_a"] == 0.0
        k_now = c.status()["tick"]
        wait_for(lambda: col.last_k() >= k_now + 25, 10, "telemetry after the actuator fault")
        tr = col.trace()
        new_fault = np.nonzero(((tr["flags"] & FLAG_FAULT) != 0) & (tr["k"] > k_en))[0]
        # the fault is heard in a write() (TPDO1 statusword / EMCY): that tick is flagged as the
        # fault tick (the loop trips the supervisor in the same tick) and records the command its
        # RPDO1 had already carried to the drive, which, in fault, applied nothing; zero after it
        j = int(new_fault[0])
        last_active = int(np.nonzero((tr["flags"][:j] & FLAG_ACTIVE) != 0)[0][-1])
        assert j - last_active == 1, (tr["i"][last_active:j + 1], tr["flags"][last_active:j + 1])
        later = tr["k"] > tr["k"][j]
        assert np.all(tr["i"][later] == 0.0)
        assert np.all((tr["flags"][later] >> 8) & 0xFF == FAULT_ACTUATOR)
        with pytest.raises(ServiceError) as ei:              # the drive stays in fault while the cause persists
            c.reset()
        assert ei.value.code == "wrong_state"
        assert ctl("amp_fault 0") == "ok"
        c.reset()
        st = c.status()
        assert st["state"] == "inactive" and st["fault"] == "none", brief(st)
        c.enable()
        k_en = c.status()["tick"]
        wait_for(lambda: col.last_k() >= k_en + int(0.5 / PERIOD_S), 10, "0.5 s after re-enabling")
        st = c.status()
        assert st["state"] == "active" and st["fault"] == "none", brief(st)
        assert emu_status(ctl)["drive_state"] == "operation enabled"

        # -- the telemetry stream as a whole: nothing lost, ticks in order ---------------------------------
        with col.lock:
            seqs = np.array([b["seq"] for b in col.tlm])
        assert np.all(np.diff(seqs) == 1), "a telemetry batch was lost"
        tr = col.trace()
        d = np.diff(tr["k"])
        assert np.all(d >= 1) and np.all(tr["flags"][1:][d > 1] & FLAG_OVERRUN)
    finally:
        c.close()
        col.stop_flag.set()
        col.join(5)

    # -- SIGTERM while active: exit 0, the drive disabled with zero current ----------------------------------
    svc_proc.send_signal(signal.SIGTERM)
    assert svc_proc.wait(30) == 0, svc_proc.stderr.read().decode()[-3000:]
    fin = log.find("final_state")
    assert fin is not None, log.events()[-5:]
    assert fin["reason"] == "SIGTERM" and fin["exit_code"] == 0
    assert fin["axis_state"] == "inactive" and fin["commanded_current_a"] == 0.0, fin
    es = emu_status(ctl)
    assert es["applied_current_a"] == 0.0 and es["drive_state"] != "operation enabled", es
    assert es["last_rpdo_controlword"] == f.CW_SHUTDOWN and es["last_rpdo_current_a"] == 0.0, es
    assert not [e for e in log.events() if e.get("event") in ("tick_exception", "command_internal_error")]

    emu_proc.send_signal(signal.SIGTERM)
    out, err = emu_proc.communicate(timeout=10)
    assert emu_proc.returncode == 0, err
    assert "emulator_stopped" in out and not stack["link"].exists()


def test_a_killed_service_leaves_the_drive_disabled_by_its_watchdog(stack):
    """A crash the process cannot handle (SIGKILL: no finally, no signal handler): the
    drive's own RPDO watchdog (docs/devices.md; 50 ms in the emulator's config) disables the
    output and raises EMCY 0x8250, so the coil carries no current."""
    ctl = stack["ctl"]
    c = Client(stack["command"], stack["telemetry"], timeout_s=10, ctx=stack["ctx"])
    try:
        c.enable()
        c.sine(0.5e-3, 2.0)                            # a current is flowing
        wait_for(lambda: abs(emu_status(ctl)["applied_current_a"]) > 1e-4, 10, "current in the coil")
        assert emu_status(ctl)["drive_state"] == "operation enabled"
        core_pid = stack["log"].find("core_started")["pid"]   # the real-time core process of `nctf serve`
        os.kill(core_pid, signal.SIGKILL)
        st = wait_for(lambda: (s := emu_status(ctl))["drive_state"] != "operation enabled" and s, 5,
                      "the drive's watchdog")
        assert st["applied_current_a"] == 0.0, st
        assert "fault" in st["drive_state"], st
        # the front-end reports the lost core and `nctf serve` exits non-zero (128 + SIGKILL)
        assert stack["svc"].wait(20) == 128 + signal.SIGKILL
        assert stack["log"].find("core_lost") is not None
        ended = stack["log"].find("core_exited")             # an end nobody asked for: at error level
        assert ended["exit_code"] == 128 + signal.SIGKILL and ended["level"] == "error", ended
    finally:
        c.close()
