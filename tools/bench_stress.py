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
import random
import re
import statistics
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable

import msgpack
import numpy as np
import zmq

ROOT = Path(__file__).resolve().parents[1]
CORE_CPU = 1                                       # --pin: [rt] cpu of the core
ALL_CPUS = set(range(os.cpu_count() or 2))
OTHER_CPUS = ALL_CPUS - {CORE_CPU} or {0}
NCTF = [sys.executable, "-m", "tools.cli"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=8.0, help="length of each case")
    p.add_argument("--rounds", type=int, default=3, help="each case this many times, between idle runs")
    p.add_argument("--seed", type=int, default=0, help="of the case order in each round")
    p.add_argument("--backends", default="sim,emulated", help="comma-separated: sim, emulated")
    p.add_argument("--json", default="", help="write the figures here too")
    p.add_argument("--tty-wait", default="", choices=("", "select", "fionread"),
                   help="emulated: [hw.interferometer] tty_wait (default: the config's)")
    p.add_argument("--serial", default="pty", choices=("pty", "tcp"),
                   help="emulated: the interferometer over the emulator's pty, or its raw TCP link (socket://)")
    p.add_argument("--pin", action="store_true", help="[rt] cpu = 1 for the core, frontend_cpu = 0 for the front-end; "
                   "the load generator on the CPUs other than the core's")


# -- the service under test -----------------------------------------------------------------------------
def _sub(pattern: str, repl: Any, text: str) -> str:
    out, n = re.subn(pattern, repl, text, count=1, flags=re.M)
    if n != 1:
        raise RuntimeError(f"config template changed: {pattern!r}")
    return out


class Stack:
    """`nctf serve` (and for `emulated`, `nctf emulate`) in a temporary directory."""

    def __init__(self, backend: str, tmp: Path, pin: bool = False, tty_wait: str = "",
                 edit: Callable[[str], str] | None = None, serial: str = "pty") -> None:
        """`edit`: applied to the config text before the service starts (tools/bench_auth.py)."""
        self.pin = pin
        self.serial = serial
        self.tty_wait = tty_wait
        self.emu = None
        self.backend = backend
        self.tmp = tmp
        self.log = tmp / f"serve-{backend}.log"
        cfg = self._emulated_config() if backend == "emulated" else self._sim_config()
        if edit is not None:
            cfg.write_text(edit(cfg.read_text()))
        if pin:
            text = _sub(r"^cpu = -?\d+", f"cpu = {CORE_CPU}", cfg.read_text())
            cfg.write_text(_sub(r"^(overrun_fault_count = )", rf"frontend_cpu = {min(OTHER_CPUS)}\n\1", text))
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
        # the device emulator is not pinned, even with --pin: on CPU0 with the front-end,
        # its SCHED_FIFO threads (~50 % of a CPU) starved the front-end (SCHED_OTHER)
        # into a core_lost / frontend_lost and the tty's kernel worker into 40 ms of
        # missing frames (sensor faults in most runs); unpinned it runs in the time
        # the core leaves on CPU1, below the core's priority
        self.emu = subprocess.Popen(NCTF + ["emulate", "--config", str(emu_toml)], cwd=ROOT,
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                    preexec_fn=lambda: os.sched_setaffinity(0, ALL_CPUS))
        ready = read_json_line(self.emu, 30)
        cfg = write_service_config(self.tmp, ready["serial_tcp"] if self.serial == "tcp" else link, ready["can_port"])
        if self.tty_wait:
            hw = self.tmp / "hw.toml"
            hw.write_text(_sub(r"^(frame_timeout_s = .*)$", rf'\1\ntty_wait = "{self.tty_wait}"', hw.read_text()))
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
    causes = {c: [b - a for a, b in zip(st0["overrun_causes"][c][:2], v[:2])]
              for c, v in st1["overrun_causes"].items()}
    devices = {k: v - st0.get("device_counters", {}).get(k, 0) for k, v in st1.get("device_counters", {}).items()}
    return {"case": name, "seconds": time.monotonic() - t0, "causes": causes, "devices": devices,
            "cpu_s": _cpu_delta(cpu0, _cpu_snapshot(stack)),
            "skipped": st1["skipped_ticks"] - st0["skipped_ticks"], "overruns": st1["overruns"] - st0["overruns"],
            "stalls": st1["stalls"] - st0["stalls"], "state": st1["state"], "fault": st1["fault"],
            "fault_detail": st1["fault_detail"], "rss_mb_before": rss0, "rss_mb_after": stack.core_rss_mb(),
            "core_alive": stack.proc.poll() is None, **extra}


CASES = ["50 clients, full rate", "1 client, 2000 pings/s", "100k-point trajectory (active)",
         "100k-point trajectory (inactive)", "a subscriber that never reads", "200,000 subscriptions",
         "controller switch while holding"]
#: the cases that issue 11 holds to 1.2x the idle run's skipped periods
TARGET_CASES = ("50 clients, full rate", "100k-point trajectory (active)", "a subscriber that never reads",
                "200,000 subscriptions")
TARGET_RATIO = 1.2


def _prepare(ctl: Ctl, name: str) -> None:
    """Every case starts from the same state: active, a sine running (the inactive
    upload: disabled), the default law."""
    if name == "100k-point trajectory (inactive)":
        ctl("disable")
        return
    if ctl("status")["result"]["state"] == "fault":
        ctl("reset")
    if ctl("status")["result"]["state"] != "active":
        ctl("enable")
    if name != "controller switch while holding" and ctl("status")["result"]["trajectory"] != "sine":
        ctl("sine", amplitude=0.5e-3, frequency=1.0)


def run_backend(backend: str, seconds: float, pin: bool = False, rounds: int = 3, seed: int = 0,
                rows: list[dict] | None = None, tty_wait: str = "", serial: str = "pty") -> list[dict]:
    """idle, case, idle, case, ..., idle: each case `rounds` times, in a shuffled order
    each round, so that every case run has an idle run of the same length, under the
    same conditions, right before and right after it. (One idle run at the start and
    one at the end would compare a case with whatever the machine did minutes away.)"""
    tmp = Path(tempfile.mkdtemp(prefix=f"nctf-stress-{backend}-"))
    stack = Stack(backend, tmp, pin, tty_wait, serial=serial)
    ctx = zmq.Context()
    ctl = Ctl(ctx, stack.command)
    rows = [] if rows is None else rows               # appended to as it goes: a failure keeps the runs so far
    rng = random.Random(seed)
    plan = ["idle"]
    for r in range(rounds):
        order = list(CASES)
        rng.shuffle(order)
        for name in order:
            plan += [name, "idle"]
    if backend == "emulated":
        plan.append("device emulator killed")       # ends the emulated stack: last
    try:
        ctl("enable")
        ctl("sine", amplitude=0.5e-3, frequency=1.0)
        time.sleep(3.0)                                  # warm-up: start-up transients are not the idle figure
        for j, name in enumerate(plan):
            _prepare(ctl, name)
            time.sleep(0.5)
            rows.append({"backend": backend, "run": j, **run_case(stack, ctx, name, seconds, ctl)})
            r = rows[-1]
            print(f"  {backend:8s} {j:3d} {name:34s} skipped {r['skipped']:5d}  state {r['state']:8s} "
                  f"fault {r['fault']:9s} rss {r['rss_mb_before']:.1f} -> {r['rss_mb_after']:.1f} MB "
                  f"causes {r['causes']} devices {r['devices']} cpu {r['cpu_s']}", flush=True)
    finally:
        ctx.destroy(0)
        rows.append({"backend": backend, "case": "exit", "exit_code": stack.stop()})
    return rows


def summarise(rows: list[dict], backend: str) -> list[dict]:
    """Per case: each run's skipped periods per second against the mean of the idle
    runs right before and after it ((case + 1) / (idle + 1), each over its own length);
    the median ratio and its range.
    The idle runs get the same treatment (each against its two neighbours): the
    spread that the method itself shows with no load at all."""
    runs = [r for r in rows if r["backend"] == backend and r["case"] != "exit"]
    by_run = {r["run"]: r for r in runs}
    out = []
    for name in ["idle"] + CASES + ["device emulator killed"]:
        mine = [r for r in runs if r["case"] == name]
        if not mine:
            continue
        ratios, baselines = [], []
        for r in mine:
            if name == "idle":
                nb = [by_run[j] for j in (r["run"] - 2, r["run"] + 2) if j in by_run and by_run[j]["case"] == "idle"]
            else:
                nb = [by_run[j] for j in (r["run"] - 1, r["run"] + 1) if j in by_run and by_run[j]["case"] == "idle"]
            if not nb:
                continue
            base = sum(x["skipped"] for x in nb) / len(nb)
            base_s = sum(x["seconds"] for x in nb) / len(nb)
            baselines.append(base)
            # per second: a case can run a little longer than `seconds` (replies drained,
            # 200k subscriptions sent: up to 7 % on the emulated stack), which counts would
            # charge to the case
            ratios.append(((r["skipped"] + 1) / r["seconds"]) / ((base + 1) / base_s))
        causes = {c: sum(r["causes"][c][1] for r in mine) for c in mine[0]["causes"]}
        devices = {k: sum(r.get("devices", {}).get(k, 0) for r in mine) for k in mine[0].get("devices", {})}
        summ = {"backend": backend, "case": name, "runs": len(mine), "skipped": [r["skipped"] for r in mine],
                "adjacent_idle": [round(b, 1) for b in baselines], "ratios": [round(x, 2) for x in ratios],
                "ratio_median": statistics.median(ratios) if ratios else float("nan"),
                "ratio_min": min(ratios) if ratios else float("nan"), "ratio_max": max(ratios) if ratios else float("nan"),
                "overruns": sum(r["overruns"] for r in mine), "skipped_by_cause": causes, "devices": devices,
                "fault_details": sorted({r["fault_detail"] for r in mine if r["fault"] != "none"}),
                "faults": sorted({r["fault"] for r in mine if r["fault"] != "none"}),
                "states": sorted({r["state"] for r in mine}),
                "rss_growth_mb_max": max(r["rss_mb_after"] - r["rss_mb_before"] for r in mine),
                "cpu_s_mean": {k: round(statistics.mean(r["cpu_s"][k] for r in mine), 2)
                               for k in ("core", "frontend", "emulator", "bench")}}
        for key in ("sent", "ok", "busy", "other", "unanswered", "uploads", "refused"):
            if key in mine[0]:
                summ[key] = sum(r.get(key, 0) for r in mine)
        if "switch_ok" in mine[0]:
            summ["switch_ok"] = all(r["switch_ok"] for r in mine)
            summ["switch_i"] = [(round(r["i_before"], 4), round(r["i_after"], 4)) for r in mine]
        if name in TARGET_CASES:
            summ["target"] = TARGET_RATIO
            summ["meets_target"] = summ["ratio_median"] <= TARGET_RATIO
        out.append(summ)
    return out


def _requests(s: dict) -> str:
    if "sent" in s:
        return (f"{s['sent']} sent: {s['ok']} ok, {s['busy']} busy, {s.get('other', 0)} other, "
                f"{s.get('unanswered', 0)} unanswered")
    if "uploads" in s:
        return f"{s['uploads']} uploads: {s['ok']} ok, {s['refused']} refused"
    if "switch_ok" in s:
        return f"switch ok {s['switch_ok']}, i " + ", ".join(f"{a:.4f} -> {b:.4f}" for a, b in s["switch_i"]) + " A"
    return ""


def run(args: argparse.Namespace) -> int:
    rows: list[dict] = []
    if args.pin:
        # the clients of a real stage run on other machines; here they share the VM, so
        # they stay off the core's CPU (with the front-end), not on top of the loop
        os.sched_setaffinity(0, OTHER_CPUS)
    backends = [b.strip() for b in args.backends.split(",")]
    started = time.strftime("%Y-%m-%d %H:%M")
    errors = {}
    for b in backends:
        try:
            run_backend(b, args.seconds, args.pin, args.rounds, args.seed, rows, args.tty_wait, args.serial)
        except Exception as exc:  # noqa: BLE001 - a stack that fails is a finding: report it, go on
            errors[b] = f"{type(exc).__name__}: {exc}"
            print(f"  {b}: the run failed: {errors[b]}", flush=True)
        if args.json:                                   # what there is so far
            Path(args.json).write_text(json.dumps({"partial": True, "runs": rows, "errors": errors}, indent=1))
    backends = [b for b in backends if b not in errors or any(r["backend"] == b and r["case"] == "idle" for r in rows)]
    summaries = [s for b in backends for s in summarise(rows, b)]
    tw = (f" --tty-wait {args.tty_wait}" if args.tty_wait else "") + (" --serial tcp" if args.serial == "tcp" else "")
    print(f"\n`nctf bench stress --seconds {args.seconds:g} --rounds {args.rounds}{' --pin' if args.pin else ''}{tw}` "
          f"({started}, {platform.machine()}, {os.cpu_count()} cpus, load average at the end "
          f"{os.getloadavg()[0]:.2f})\n")
    print("| backend | case | runs | skipped periods, each run | adjacent idle runs' mean | vs idle: median (range) "
          "| skipped by cause: wake / read / tick / after | faults | core RSS growth max [MB] | requests |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for s in summaries:
        c = s["skipped_by_cause"]
        flag = "" if "target" not in s else (" ✓" if s["meets_target"] else " ✗")
        print(f"| {s['backend']} | {s['case']} | {s['runs']} | {', '.join(map(str, s['skipped']))} | "
              f"{', '.join(f'{b:g}' for b in s['adjacent_idle'])} | "
              f"**{s['ratio_median']:.2f}**{flag} ({s['ratio_min']:.2f}-{s['ratio_max']:.2f}) | "
              f"{c['wake']} / {c['read']} / {c['tick']} / {c['after']} | {', '.join(s['faults']) or 'none'} | "
              f"{s['rss_growth_mb_max']:.1f} | {_requests(s)} |")
    for b in backends:
        ex = next((r for r in rows if r["backend"] == b and r["case"] == "exit"), {"exit_code": "?"})
        print(f"| {b} | exit code after SIGTERM | {ex['exit_code']} | | | | | | | |")
    for b, e in errors.items():
        print(f"\n{b}: the run failed: {e}")
    if args.json:
        Path(args.json).write_text(json.dumps({"command": f"nctf bench stress --seconds {args.seconds:g} "
                                               f"--rounds {args.rounds}{' --pin' if args.pin else ''}{tw}",
                                               "started": started, "machine": platform.machine(),
                                               "cpus": os.cpu_count(), "errors": errors, "summary": summaries,
                                               "runs": rows},
                                              indent=1))
    return 0
