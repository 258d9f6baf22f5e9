"""`nctf bench stress`: what outside clients can do to the loop (issue 11), measured
side by side in one invocation: for each case, the loop's skipped periods, faults and
the core's RSS against an idle run of the same length, on the sim backend and on the
emulated devices (`nctf emulate` + the hw drivers). A sine runs in every case but the
inactive upload, as it would during an experiment.

Cases: idle; 50 concurrent DEALER clients at full rate; one client at 2000 pings/s;
100,000-point trajectory uploads (active, and refused while inactive); a subscriber
that never reads; 200,000 distinct subscriptions from an XSUB; a controller switch
while holding; and (emulated) the device emulator killed during a sine, which must
be a fault with zero current and a core that keeps serving.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zmq

ROOT = Path(__file__).resolve().parents[1]
NCTF = [sys.executable, "-m", "tools.cli"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=8.0, help="length of each case")
    p.add_argument("--backends", default="sim,emulated", help="comma-separated: sim, emulated")
    p.add_argument("--json", default="", help="write the figures here too")
    p.add_argument("--pin", action="store_true", help="[rt] cpu = 1 for the core, frontend_cpu = 0 for the front-end")


# -- the service under test -----------------------------------------------------------------------------
def _sub(pattern: str, repl: Any, text: str) -> str:
    out, n = re.subn(pattern, repl, text, count=1, flags=re.M)
    if n != 1:
        raise RuntimeError(f"config template changed: {pattern!r}")
    return out


class Stack:
    """`nctf serve` (and for `emulated`, `nctf emulate`) in a temporary directory."""

    def __init__(self, backend: str, tmp: Path, pin: bool = False) -> None:
        self.pin = pin
        self.backend = backend
        self.tmp = tmp
        self.log = tmp / f"serve-{backend}.log"
        self.emu: subprocess.Popen | None = None
        cfg = self._emulated_config() if backend == "emulated" else self._sim_config()
        if pin:
            text = _sub(r"^cpu = -?\d+", "cpu = 1", cfg.read_text())
            cfg.write_text(_sub(r"^(overrun_fault_count = )", r"frontend_cpu = 0\n\1", text))
        self.proc = subprocess.Popen(NCTF + ["serve", "--config", str(cfg), "--command", "tcp://127.0.0.1:*",
                                             "--telemetry", "tcp://127.0.0.1:*", "--log-file", str(self.log)],
                                     cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        ev = self.wait_event("listening", 60)
        self.command, self.telemetry = ev["command"], ev["telemetry"]
        self.core_pid = self.wait_event("core_started", 5)["pid"]
        self.frontend_pid = self.wait_event("frontend_started", 5)["pid"]

    def _sim_config(self) -> Path:
        text = (ROOT / "config" / "sim.toml").read_text()
        for key in ("design", "controllers"):
            text = _sub(rf'^{key} = "(.*?)"', lambda m, k=key: f'{k} = "{ROOT / "config" / m.group(1)}"', text)
        out = self.tmp / "sim.toml"
        out.write_text(text)
        return out

    def _emulated_config(self) -> Path:
        sys.path.insert(0, str(ROOT / "tests"))
        from test_end_to_end_hw import read_json_line, write_configs, write_service_config  # the tests' recipe
        emu_toml, link = write_configs(self.tmp)
        self.emu = subprocess.Popen(NCTF + ["emulate", "--config", str(emu_toml)], cwd=ROOT,
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        ready = read_json_line(self.emu, 30)
        cfg = write_service_config(self.tmp, link, ready["can_port"])
        # the deployment's own overrun policy, not the tests' switch: a fault here is a finding
        cfg.write_text(cfg.read_text().replace("overrun_fault = false\n", ""))
        return cfg

    def events(self) -> list[dict]:
        if not self.log.exists():
            return []
        out = []
        for ln in self.log.read_text().splitlines():
            try:
                out.append(json.loads(ln))
            except ValueError:
                pass
        return out

    def wait_event(self, name: str, timeout_s: float) -> dict:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            evs = [e for e in self.events() if e.get("event") == name]
            if evs:
                return evs[-1]
            if self.proc.poll() is not None:
                raise RuntimeError(f"nctf serve exited {self.proc.returncode}: {self.proc.stderr.read().decode()[-2000:]}")
            time.sleep(0.05)
        raise RuntimeError(f"no {name!r} event")

    def core_rss_mb(self) -> float:
        try:
            for ln in Path(f"/proc/{self.core_pid}/status").read_text().splitlines():
                if ln.startswith("VmRSS:"):
                    return int(ln.split()[1]) / 1024.0
        except OSError:
            pass
        return float("nan")

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait()
        if self.emu is not None and self.emu.poll() is None:
            self.emu.kill()
            self.emu.wait(10)
        return rc


def _cpu_s(pid: int | None) -> float:
    """CPU time (user + system) of a process, all its threads [s]."""
    if pid is None:
        return float("nan")
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _steal_s() -> dict[str, float]:
    """Per CPU: time the hypervisor gave this VM's vCPU to someone else [s] (/proc/stat)."""
    out = {}
    hz = os.sysconf("SC_CLK_TCK")
    for ln in Path("/proc/stat").read_text().splitlines():
        if ln.startswith("cpu") and ln[3:4].isdigit():
            f = ln.split()
            out[f[0]] = int(f[8]) / hz
    return out


def _cpu_snapshot(stack: "Stack") -> dict[str, Any]:
    return {"core": _cpu_s(stack.core_pid), "frontend": _cpu_s(stack.frontend_pid),
            "emulator": _cpu_s(stack.emu.pid if stack.emu is not None else None),
            "bench": _cpu_s(os.getpid()), "steal": _steal_s()}


def _cpu_delta(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    out = {k: round(b[k] - a[k], 2) for k in ("core", "frontend", "emulator", "bench")}
    out["steal"] = {c: round(b["steal"][c] - a["steal"].get(c, 0.0), 2) for c in b["steal"]}
    return out


class Ctl:
    """A plain REQ-like DEALER for set-up commands (not part of the load)."""

    def __init__(self, ctx: zmq.Context, endpoint: str) -> None:
        self.s = ctx.socket(zmq.DEALER)
        self.s.setsockopt(zmq.LINGER, 0)
        self.s.connect(endpoint)
        self.n = 0

    def __call__(self, cmd: str, **args: Any) -> dict:
        self.n += 1
        self.s.send(msgpack.packb({"cmd": cmd, "id": self.n, **args}, use_bin_type=True))
        end = time.monotonic() + 10
        while time.monotonic() < end:
            if self.s.poll(int((end - time.monotonic()) * 1000) + 1):
                rep = msgpack.unpackb(self.s.recv())
                if rep.get("id") == self.n:
                    return rep
        raise RuntimeError(f"no reply to {cmd}")


# -- the load ---------------------------------------------------------------------------------------------
def clients_at_full_rate(ctx, endpoint: str, n_clients: int, seconds: float, rate_hz: float = 0.0) -> dict:
    """n DEALERs each keeping 8 requests in flight (rate_hz = 0) or sending at rate_hz."""
    counts = {"sent": 0, "ok": 0, "busy": 0, "other": 0}
    lock = threading.Lock()
    stop = time.monotonic() + seconds

    def one() -> None:
        s = ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        s.connect(endpoint)
        sent = got = ok = busy = other = 0
        period = 1.0 / rate_hz if rate_hz else 0.0
        t_next = time.monotonic()
        while time.monotonic() < stop:
            if (rate_hz and time.monotonic() >= t_next) or (not rate_hz and sent - got < 8):
                s.send(msgpack.packb({"cmd": "ping" if sent % 2 else "status", "id": sent}))
                sent += 1
                t_next += period
                continue
            if s.poll(1 if rate_hz else 20):
                rep = msgpack.unpackb(s.recv())
                got += 1
                if rep.get("ok"):
                    ok += 1
                elif rep["error"]["code"] == "busy":
                    busy += 1
                else:
                    other += 1
        end = time.monotonic() + 5
        while got < sent and time.monotonic() < end:     # every request answered?
            if s.poll(100):
                rep = msgpack.unpackb(s.recv())
                got += 1
                ok += bool(rep.get("ok"))
                busy += (not rep.get("ok")) and rep["error"]["code"] == "busy"
        s.close(0)
        with lock:
            counts["sent"] += sent
            counts["ok"] += ok
            counts["busy"] += busy
            counts["other"] += other
            counts.setdefault("unanswered", 0)
            counts["unanswered"] += sent - got

    threads = [threading.Thread(target=one) for _ in range(n_clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return counts


def run_case(stack: Stack, ctx, name: str, seconds: float, ctl: Ctl) -> dict:
    st0 = ctl("status")["result"]
    rss0 = stack.core_rss_mb()
    cpu0 = _cpu_snapshot(stack)
    t0 = time.monotonic()
    extra: dict[str, Any] = {}
    if name.startswith("idle"):
        time.sleep(seconds)
    elif name == "50 clients, full rate":
        extra = clients_at_full_rate(ctx, stack.command, 50, seconds)
    elif name == "1 client, 2000 pings/s":
        extra = clients_at_full_rate(ctx, stack.command, 1, seconds, rate_hz=2000.0)
    elif name.startswith("100k-point trajectory"):
        x = st0["xr"]
        pts = (x + 2e-6 * np.sin(np.linspace(0, 2 * np.pi, 100_000))).astype("<f8").tobytes()
        n = ok = refused = 0
        while time.monotonic() - t0 < seconds:
            rep = ctl("trajectory", dt=1e-3, points=pts)
            n += 1
            ok += bool(rep["ok"])
            refused += (not rep["ok"])
            time.sleep(0.5)
        extra = {"uploads": n, "ok": ok, "refused": refused}
    elif name == "a subscriber that never reads":
        s = ctx.socket(zmq.SUB)
        s.setsockopt(zmq.RCVHWM, 1)
        s.setsockopt(zmq.RCVBUF, 4096)
        s.setsockopt(zmq.SUBSCRIBE, b"")
        s.connect(stack.telemetry)
        time.sleep(seconds)
        s.close(0)
    elif name == "200,000 subscriptions":
        x = ctx.socket(zmq.XSUB)
        x.setsockopt(zmq.SNDHWM, 0)
        x.connect(stack.telemetry)
        for j in range(200_000):
            x.send(b"\x01" + f"flood-{j}".encode())
        while time.monotonic() - t0 < seconds:
            time.sleep(0.1)
        x.close(0)
    elif name == "controller switch while holding":
        ctl("hold")
        time.sleep(0.5)
        i_before = ctl("status")["result"]["i"]
        rep = ctl("controller", name="pddo-b")
        time.sleep(seconds / 2)
        rep2 = ctl("controller", name="ar-cm")
        extra = {"switch_ok": bool(rep["ok"] and rep2["ok"]), "i_before": i_before,
                 "i_after": ctl("status")["result"]["i"]}
        time.sleep(max(0.0, seconds - (time.monotonic() - t0)))
    elif name == "device emulator killed":
        stack.emu.kill()
        stack.emu.wait(10)
        time.sleep(seconds)
    time.sleep(max(0.0, seconds - (time.monotonic() - t0)))
    st1 = ctl("status")["result"]
    causes = {c: [b - a for a, b in zip(st0["overrun_causes"][c][:2], v[:2])] + [v[2]]
              for c, v in st1["overrun_causes"].items()}
    return {"case": name, "seconds": time.monotonic() - t0, "causes": causes,
            "cpu_s": _cpu_delta(cpu0, _cpu_snapshot(stack)),
            "skipped": st1["skipped_ticks"] - st0["skipped_ticks"], "overruns": st1["overruns"] - st0["overruns"],
            "stalls": st1["stalls"] - st0["stalls"], "state": st1["state"], "fault": st1["fault"],
            "fault_detail": st1["fault_detail"], "rss_mb_before": rss0, "rss_mb_after": stack.core_rss_mb(),
            "core_alive": stack.proc.poll() is None, **extra}


CASES = ["idle", "50 clients, full rate", "1 client, 2000 pings/s", "100k-point trajectory (active)",
         "100k-point trajectory (inactive)", "a subscriber that never reads", "200,000 subscriptions",
         "controller switch while holding"]


def run_backend(backend: str, seconds: float, pin: bool = False) -> list[dict]:
    tmp = Path(tempfile.mkdtemp(prefix=f"nctf-stress-{backend}-"))
    stack = Stack(backend, tmp, pin)
    ctx = zmq.Context()
    ctl = Ctl(ctx, stack.command)
    rows = []
    try:
        ctl("enable")
        ctl("sine", amplitude=0.5e-3, frequency=1.0)
        time.sleep(3.0)                                  # warm-up: start-up transients are not the idle figure
        cases = CASES + ["idle (again)"] + (["device emulator killed"] if backend == "emulated" else [])
        for name in cases:
            if name == "100k-point trajectory (inactive)":
                ctl("disable")
            else:
                st = ctl("status")["result"]
                if st["state"] == "fault":
                    ctl("reset")
                if ctl("status")["result"]["state"] != "active":
                    ctl("enable")
                if name not in ("controller switch while holding",) and ctl("status")["result"]["trajectory"] != "sine":
                    ctl("sine", amplitude=0.5e-3, frequency=1.0)
            time.sleep(0.5)
            rows.append({"backend": backend, **run_case(stack, ctx, name, seconds, ctl)})
            r = rows[-1]
            print(f"  {backend:8s} {name:36s} skipped {r['skipped']:6d}  state {r['state']:8s} "
                  f"fault {r['fault']:9s} rss {r['rss_mb_before']:.1f} -> {r['rss_mb_after']:.1f} MB "
                  f"causes {r['causes']} cpu {r['cpu_s']}", flush=True)
    finally:
        ctx.destroy(0)
        rows.append({"backend": backend, "case": "exit", "exit_code": stack.stop()})
    return rows


def run(args: argparse.Namespace) -> int:
    rows: list[dict] = []
    for b in args.backends.split(","):
        rows += run_backend(b.strip(), args.seconds, args.pin)
    print(f"\n`nctf bench stress --seconds {args.seconds:g}{' --pin' if args.pin else ''}` ({platform.machine()}, {os.cpu_count()} cpus, "
          f"load average {os.getloadavg()[0]:.2f})\n")
    print("| backend | case | skipped periods | vs idle | overruns | state after | fault | core RSS before -> after [MB] | requests |")
    print("|---|---|---|---|---|---|---|---|---|")
    for b in args.backends.split(","):
        idle = next(r for r in rows if r["backend"] == b.strip() and r["case"] == "idle")
        for r in rows:
            if r["backend"] != b.strip() or r["case"] == "exit":
                continue
            ratio = (r["skipped"] + 1) / (idle["skipped"] + 1)
            req = ""
            if "sent" in r:
                req = f"{r['sent']} sent: {r['ok']} ok, {r['busy']} busy, {r.get('other', 0)} other, {r.get('unanswered', 0)} unanswered"
            elif "uploads" in r:
                req = f"{r['uploads']} uploads: {r['ok']} ok, {r['refused']} refused"
            elif "switch_ok" in r:
                req = f"switch ok {r['switch_ok']}, i {r['i_before']:.4f} -> {r['i_after']:.4f} A"
            print(f"| {b} | {r['case']} | {r['skipped']} | {ratio:.2f} | {r['overruns']} | {r['state']} | "
                  f"{r['fault']} | {r['rss_mb_before']:.1f} -> {r['rss_mb_after']:.1f} | {req} |")
        ex = next(r for r in rows if r["backend"] == b.strip() and r["case"] == "exit")
        print(f"| {b} | exit code after SIGTERM | {ex['exit_code']} | | | | | | |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0
