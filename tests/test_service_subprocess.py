"""`nctf serve` as a subprocess on the emulated stage (sim backend, real-time clock):
plain pyzmq + msgpack clients, the project's Client and CLI, and the shutdown paths
(SIGTERM, SIGINT, a normal end) each leaving the amplifier disabled with zero current.
No timing assertions: only generous timeouts."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq

from controller.loop.recorder import FLAG_ACTIVE, FLAG_OVERRUN

ROOT = Path(__file__).resolve().parents[1]
NCTF = [sys.executable, "-m", "tools.cli"]


def sim_config(tmp_path: Path) -> Path:
    """config/sim.toml with the overrun fault switched off, explicitly: these tests are
    about the protocol and the shutdown paths, not about how a shared machine schedules
    the service (the overrun fault is tested on the virtual clock, test_supervisor.py)."""
    cfg = tmp_path / "sim.toml"
    if not cfg.exists():
        text = (ROOT / "config" / "sim.toml").read_text()
        text, n = re.subn(r"^(overrun_fault_count = )", r"overrun_fault = false\n\1", text, count=1, flags=re.M)
        assert n == 1, "config/sim.toml changed: no overrun_fault_count"
        for key in ("design", "controllers"):
            text, n = re.subn(rf'^{key} = "(.*?)"', lambda m, k=key: f'{k} = "{ROOT / "config" / m.group(1)}"',
                              text, count=1, flags=re.M)
            assert n == 1, f"config/sim.toml changed: no {key}"
        cfg.write_text(text)
    return cfg


class Server:
    def __init__(self, tmp_path: Path, *extra: str, new_session: bool = False, env: dict | None = None) -> None:
        self.log = tmp_path / f"serve-{time.monotonic_ns()}.log"
        self.proc = subprocess.Popen(
            NCTF + ["serve", "--config", str(sim_config(tmp_path)), "--command", "tcp://127.0.0.1:*",
                    "--telemetry", "tcp://127.0.0.1:*", "--log-file", str(self.log), *extra],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=new_session, env=env)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            ev = self.find("listening")
            if ev:
                self.command, self.telemetry = ev["command"], ev["telemetry"]
                return
            if self.proc.poll() is not None:
                raise AssertionError(f"serve exited {self.proc.returncode}: {self.proc.stderr.read().decode()}")
            time.sleep(0.05)
        raise AssertionError("serve did not start")

    def events(self):
        if not self.log.exists():
            return []
        return [json.loads(ln) for ln in self.log.read_text().splitlines() if ln.strip()]

    def find(self, name):
        evs = [e for e in self.events() if e.get("event") == name]
        return evs[-1] if evs else None

    def stop(self, sig=signal.SIGTERM, timeout=30) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        return self.proc.wait(timeout)


def request(sock, **req):
    sock.send(msgpack.packb(req))
    assert sock.poll(10000), "no reply"
    return msgpack.unpackb(sock.recv())


def assert_safe_final_state(srv, code):
    fin = srv.find("final_state")
    assert fin is not None, srv.events()[-5:]
    assert fin["axis_state"] in ("inactive", "fault") and fin["commanded_current_a"] == 0.0
    assert fin["applied_current_a"] == 0.0   # the emulated coil carries no current
    assert fin["exit_code"] == code
    return fin


def test_plain_zmq_step_settles_no_batch_lost_sigterm_disables(tmp_path):
    srv = Server(tmp_path)
    ctx = zmq.Context()
    try:
        req = ctx.socket(zmq.REQ)
        req.connect(srv.command)
        sub = ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.RCVHWM, 100000)
        for t in (b"tlm", b"evt"):
            sub.setsockopt(zmq.SUBSCRIBE, t)
        sub.connect(srv.telemetry)
        assert sub.poll(10000), "no telemetry"          # subscription is live from here on
        first = sub.recv_multipart()
        assert request(req, cmd="status", id=1)["result"]["state"] == "inactive"
        assert request(req, cmd="enable", id=2)["ok"]
        rep = request(req, cmd="step", id=3, target=1e-3)
        assert rep["ok"] and rep["id"] == 3
        k_step = rep["result"]["k0"]
        msgs = [first]
        t_end = time.monotonic() + 3.5                  # give the step >= 3 s of loop time
        while time.monotonic() < t_end:
            if sub.poll(1000):
                msgs.append(sub.recv_multipart())
        assert request(req, cmd="status", id=4)["result"]["state"] == "active"
        assert srv.stop(signal.SIGTERM) == 0
        # the rest: the final (short) batch and the shutdown event
        t_end = time.monotonic() + 10
        while time.monotonic() < t_end:
            if not sub.poll(500):
                continue
            m = sub.recv_multipart()
            msgs.append(m)
            if m[0] == b"evt" and msgpack.unpackb(m[1])["kind"] == "shutdown":
                break
        else:
            raise AssertionError("no shutdown event")
    finally:
        ctx.destroy(0)
        if srv.proc.poll() is None:
            srv.proc.kill()
    fin = assert_safe_final_state(srv, 0)
    evt = [msgpack.unpackb(m[1]) for m in msgs if m[0] == b"evt"]
    assert [e["cmd"] for e in evt if e["kind"] == "command"] == ["enable", "step"]
    assert next(e for e in evt if e["kind"] == "state" and e["state"] == "active")["previous"] == "inactive"
    assert np.all(np.diff([e["seq"] for e in evt]) == 1)
    tlm = [msgpack.unpackb(m[1]) for m in msgs if m[0] == b"tlm"]
    seqs = np.array([b["seq"] for b in tlm])
    assert np.all(np.diff(seqs) == 1), "a telemetry batch was lost"
    arr = {n: np.concatenate([np.frombuffer(b[n], b["dtypes"][n]) for b in tlm]) for n in ("k", "x", "flags", "t")}
    for b in tlm:
        assert b["v"] == 1 and np.frombuffer(b["k"], "<i8")[0] == b["k0"] and len(b["x"]) == 8 * b["n"]
    k = arr["k"]
    # every tick index once: strictly increasing; a gap only where an overrun skipped periods
    d = np.diff(k)
    assert np.all(d >= 1)
    assert np.all(arr["flags"][1:][d > 1] & FLAG_OVERRUN)
    assert k[-1] + 1 == fin["ticks_run"] + fin["skipped_ticks"]      # up to the very last tick run
    assert len(np.unique(k)) == len(k)
    # the stage settled within 100 nm of the target: the last 0.2 s before SIGTERM
    active = (arr["flags"] & FLAG_ACTIVE) > 0
    xa, ka = arr["x"][active], k[active]
    assert ka[-1] - k_step >= 3.0 / 400e-6 * 0.95
    tail = xa[ka >= ka[-1] - 500]
    assert np.max(np.abs(tail - 1e-3)) < 100e-9, np.max(np.abs(tail - 1e-3))


def test_sigint_leaves_it_disabled(tmp_path):
    srv = Server(tmp_path)
    ctx = zmq.Context()
    try:
        s = ctx.socket(zmq.DEALER)                       # DEALER clients work too
        s.connect(srv.command)
        assert request(s, cmd="enable")["ok"]
        assert request(s, cmd="sine", amplitude=1e-3, frequency=2.0)["ok"]
        time.sleep(0.5)                                  # let it move (a real process: no virtual clock)
        assert request(s, cmd="status")["result"]["i"] != 0.0
    finally:
        ctx.destroy(0)
    assert srv.stop(signal.SIGINT) == 0
    fin = assert_safe_final_state(srv, 0)
    assert fin["reason"] == "SIGINT"


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_to_the_whole_process_group_is_a_clean_stop_exit_0(tmp_path, sig):
    """systemctl stop (KillMode=control-group) and Ctrl-C signal every process of the
    service, and the launcher forwards one more to the core: the second one must not
    kill the core in its last steps (it exited 143 / 130 with the drive already safe,
    so systemd reported a stopped unit as failed)."""
    srv = Server(tmp_path, new_session=True)
    ctx = zmq.Context()
    try:
        s = ctx.socket(zmq.DEALER)
        s.connect(srv.command)
        assert request(s, cmd="enable")["ok"]
        assert request(s, cmd="sine", amplitude=1e-3, frequency=2.0)["ok"]
        time.sleep(0.5)
    finally:
        ctx.destroy(0)
    os.killpg(srv.proc.pid, sig)
    assert srv.proc.wait(30) == 0
    fin = assert_safe_final_state(srv, 0)
    assert fin["reason"] == sig.name


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[-1].split()[0] != "Z"
    except OSError:
        return False


def test_a_serve_killed_with_sigkill_leaves_its_runtime_dir_which_the_next_one_removes(tmp_path):
    """SIGKILL gives the launcher no chance to clean its sockets and trajectory slots
    (memory, on /dev/shm); its core and front-end die with it (PR_SET_PDEATHSIG). The
    next `nctf serve` removes that directory, and only directories of launchers gone."""
    run = tmp_path / "run"
    run.mkdir(mode=0o700)
    env = {**os.environ, "XDG_RUNTIME_DIR": str(run)}
    unmarked = run / "nctf-unmarked"                   # no owner: an in-process service's, left alone
    unmarked.mkdir()
    srv = Server(tmp_path, env=env)
    left = [d for d in run.glob("nctf-*") if (d / "owner").exists()]
    assert len(left) == 1, list(run.iterdir())
    left = left[0]
    pids = [srv.find("core_started")["pid"], srv.find("frontend_started")["pid"]]
    srv.proc.kill()
    srv.proc.wait(10)
    deadline = time.monotonic() + 15
    while any(_running(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_running(p) for p in pids), "core or front-end outlived its launcher"
    assert left.exists() and any(left.iterdir())       # nobody left to remove it
    srv2 = Server(tmp_path, "--seconds", "1", env=env)
    assert srv2.proc.wait(30) == 0
    assert not left.exists() and unmarked.exists()
    assert srv2.find("stale_runtime_dir_removed")["path"] == str(left)
    assert sorted(run.iterdir()) == [unmarked]         # and its own is gone at its end


def test_the_front_end_and_its_threads_run_at_the_configured_nice_value(tmp_path):
    """[rt] frontend_nice (default -10): a loaded machine must not starve the process that
    answers status and estop (helper review: 45 s without an answer at load 5). Every
    thread of it, zmq's I/O threads included, has the value; without CAP_SYS_NICE the
    refusal is logged."""
    srv = Server(tmp_path)
    try:
        pid = srv.find("frontend_started")["pid"]
        nice = {}
        for task in Path(f"/proc/{pid}/task").iterdir():
            fields = (task / "stat").read_text().rsplit(")", 1)[-1].split()
            nice[task.name] = int(fields[16])          # field 19 of proc(5): nice
        assert len(nice) >= 2                           # the main thread and zmq's
        if os.geteuid() == 0 or srv.find("frontend_nice"):
            assert set(nice.values()) == {-10}, nice
            assert srv.find("frontend_nice")["nice"] == -10
        else:
            assert srv.find("frontend_nice_refused")["nice"] == -10
    finally:
        assert srv.stop() == 0


def test_normal_end_leaves_it_disabled(tmp_path):
    srv = Server(tmp_path, "--seconds", "1.5")
    ctx = zmq.Context()
    try:
        s = ctx.socket(zmq.REQ)
        s.connect(srv.command)
        assert request(s, cmd="enable")["ok"]
        assert request(s, cmd="step", target=0.5e-3)["ok"]
    finally:
        ctx.destroy(0)
    assert srv.proc.wait(30) == 0
    fin = assert_safe_final_state(srv, 0)
    assert fin["reason"] == "normal"


def test_client_cli_record_plot_and_bad_input_over_the_wire(tmp_path):
    from controller.service.client import Client, ServiceError
    srv = Server(tmp_path)
    try:
        with Client(srv.command, srv.telemetry, timeout_s=10) as c:
            # bad input on the wire: replies with its code, the loop runs on, nothing moves
            st0 = c.status()
            for raw, code in ((b"\xc1\xc1", "bad_request"), (msgpack.packb({"cmd": "fly"}), "unknown_command"),
                              (msgpack.packb({"cmd": "step", "target": float("nan")}), "bad_argument"),
                              (msgpack.packb({"cmd": "step", "target": 1.0}), "out_of_range"),
                              (msgpack.packb({"cmd": "step", "target": 1e-3}), "wrong_state")):
                rep = c.request_raw(raw)
                assert rep["ok"] is False and rep["error"]["code"] == code
            st1 = c.status()
            assert st1["tick"] > st0["tick"] and st1["state"] == "inactive" and st1["x"] == st0["x"]
            with pytest.raises(ServiceError) as ei:
                c.controller("pid")
            assert ei.value.code == "bad_argument"
            # the class: enable, move_to, sine, subscribe with gap detection
            assert c.wait_subscribed()
            c.enable()
            res = c.move_to(0.2e-3, 5e-3, 0.1)
            assert res["duration_s"] > 0
            batches = []
            for b in c.subscribe(timeout_s=5):
                batches.append(b)
                if len(batches) >= 60:
                    break
            assert sum(b.gap for b in batches) == 0
            assert all(b.k[0] == b.k0 and len(b.x) == b.n for b in batches)
            c.sine(0.1e-3, 1.0)
            assert c.status()["trajectory"] == "sine"
            c.hold()
        # the command line
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        ep = ["--command-endpoint", srv.command, "--telemetry-endpoint", srv.telemetry]
        out = subprocess.run(NCTF + ["client", *ep, "status"], capture_output=True, text=True, cwd=ROOT, env=env,
                             timeout=60)
        assert out.returncode == 0 and json.loads(out.stdout)["result"]["state"] == "active"
        out = subprocess.run(NCTF + ["client", *ep, "step", "0.05"], capture_output=True, text=True, cwd=ROOT,
                             env=env, timeout=60)
        assert out.returncode == 1 and json.loads(out.stdout)["error"]["code"] == "out_of_range"
        npz = tmp_path / "rec.npz"
        out = subprocess.run(NCTF + ["record", *ep, "--seconds", "0.5", "--out", str(npz)], capture_output=True,
                             text=True, cwd=ROOT, env=env, timeout=60)
        assert out.returncode == 0, out.stderr
        d = np.load(npz)
        # no lost batch, and 0.5 s of loop time covered (by tick index: the core may skip
        # periods on a busy machine, which leaves holes in k but loses no batch)
        assert int(d["gaps"]) == 0 and d["k"][-1] - d["k"][0] >= 0.4 / 400e-6 and np.all(np.diff(d["k"]) >= 1)
        assert set("k t xr x e i late flags".split()) <= set(d.files)
        meta = json.loads(str(d["meta"]))
        assert float(d["dt"]) == 400e-6 and meta["complete"] is True and meta["seconds_recorded"] >= 0.4
        out = subprocess.run(NCTF + ["plot", str(npz)], capture_output=True, text=True, cwd=ROOT, env=env, timeout=60)
        assert out.returncode == 0 and npz.with_suffix(".png").stat().st_size > 10000
        # a recording the service's stop cuts short says so (exit 4) and keeps what came
        short = tmp_path / "short.npz"
        rec = subprocess.Popen(NCTF + ["record", *ep, "--seconds", "60", "--out", str(short)], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
        time.sleep(3.0)                                     # subscribed and recording
    finally:
        code = srv.stop()
    assert code == 0
    assert_safe_final_state(srv, 0)
    _, err = rec.communicate(timeout=60)
    assert rec.returncode == 4 and "stopped after" in err, err
    meta = json.loads(str(np.load(short)["meta"]))
    assert meta["complete"] is False and 0.5 < meta["seconds_recorded"] < 60


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs to pin the core apart")
def test_pinned_core_has_its_cpu_to_itself(tmp_path):
    """[rt] cpu and frontend_cpu: the core's loop thread runs on its CPU, and no other
    thread of the core or the front-end may run there (zmq's I/O threads, a BLAS worker
    started at import): on a kernel that does not preempt inside system calls, their
    copies would delay the loop's wake-up (docs/service.md)."""
    cpus = sorted(os.sched_getaffinity(0))
    assert len(cpus) >= 2, f"this test process was pinned to {cpus} by an earlier test"
    core_cpu, front_cpu = cpus[-1], cpus[0]
    cfg = sim_config(tmp_path)
    text = re.sub(r"^cpu = -?\d+", f"cpu = {core_cpu}\nfrontend_cpu = {front_cpu}", cfg.read_text(), count=1,
                  flags=re.M)
    cfg.write_text(text)
    srv = Server(tmp_path)
    try:
        core_pid, front_pid = srv.find("core_started")["pid"], srv.find("frontend_started")["pid"]

        def cpu_set(text):                                   # "0-2,5" -> {0, 1, 2, 5}
            out = set()
            for part in text.split(","):
                lo, _, hi = part.partition("-")
                out |= set(range(int(lo), int(hi or lo) + 1))
            return out

        def threads(pid):
            out = {}
            for task in Path(f"/proc/{pid}/task").iterdir():
                status = (task / "status").read_text()
                allowed = next(ln.split(":", 1)[1].strip() for ln in status.splitlines()
                               if ln.startswith("Cpus_allowed_list"))
                out[int(task.name)] = cpu_set(allowed)
            return out

        # zmq's threads apply their CPU set themselves when they first run (libzmq's
        # thread routine): on a busy machine give them a moment
        end = time.monotonic() + 10.0
        while True:
            core, front = threads(core_pid), threads(front_pid)
            settled = all(core_cpu not in allowed for tid, allowed in core.items() if tid != core_pid)
            if settled or time.monotonic() > end:
                break
            time.sleep(0.1)
        assert core.pop(core_pid) == {core_cpu}, core        # the loop: the core's main thread
        assert core, "the core has its zmq I/O threads"
        assert all(core_cpu not in allowed for allowed in core.values()), core
        assert all(allowed == {front_cpu} for allowed in front.values()), front
    finally:
        assert srv.stop() == 0


def _sigint_as_from_a_terminal() -> None:
    """A command typed at a shell prompt starts with SIGINT at its default; this test
    process may have it ignored (started in the background by a shell without job
    control, as a CI job can be), and a child inherits that."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _sigint_as_in_the_background() -> None:
    """`nctf serve &` in a script: the shell starts it with SIGINT ignored."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.parametrize("delay_s, start", [(0.6, _sigint_as_from_a_terminal), (1.2, _sigint_as_from_a_terminal),
                                            (2.0, _sigint_as_from_a_terminal), (0.6, _sigint_as_in_the_background)],
                         ids=["0.6", "1.2", "2.0", "0.6-sigint-ignored-at-start"])
def test_a_ctrl_c_during_start_up_stops_cleanly_without_a_traceback(tmp_path, delay_s, start):
    """Ctrl-C reaches the whole process group, also while the processes still import
    (a review got KeyboardInterrupt tracebacks in the first ~1.2 s): a clean exit (0 for
    a stop by signal, 130 if the launcher itself was still starting), no traceback, no
    process left. (Not at 0.1 s: there the launcher's interpreter is still in its own
    start-up, where a SIGINT can end it with Python's "init_import_site" fatal error,
    before any code of ours runs.) Also when it started with SIGINT ignored, as a
    background job of a script does: the service stops on SIGINT once started, so it
    does in its first second too (a CI run started in the background lost this one
    at 0.6 s and served on)."""
    proc = subprocess.Popen(NCTF + ["serve", "--config", str(sim_config(tmp_path)), "--command", "tcp://127.0.0.1:*",
                                    "--telemetry", "tcp://127.0.0.1:*", "--log-file", str(tmp_path / "serve.log")],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
                            preexec_fn=start)
    try:
        time.sleep(delay_s)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:                          # never leave a service running (it did once)
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode in (0, 130), err.decode()[-2000:]
    assert b"Traceback" not in err, err.decode()[-3000:]
    end = time.monotonic() + 10
    while time.monotonic() < end:
        try:
            os.killpg(proc.pid, 0)                       # anyone of the group left?
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        raise AssertionError("processes of the service left after the stop")


def test_nctf_client_plays_a_trajectory_file(tmp_path):
    pts = tmp_path / "ramp.txt"
    pts.write_text("# m, one per line\n" + "\n".join(f"{x:.9e}" for x in np.linspace(0.0, 50e-6, 101)) + "\n")
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2\n3 4\n")
    srv = Server(tmp_path)
    try:
        ep = ["--command-endpoint", srv.command, "--telemetry-endpoint", srv.telemetry, "--timeout", "20"]
        run = lambda *a: subprocess.run(NCTF + ["client", *ep, *a], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert run("enable").returncode == 0
        r = run("trajectory", str(pts), "--dt", "0.002")
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["result"]["duration_s"] == pytest.approx(0.2, abs=0.01)
        r = run("trajectory", str(bad), "--dt", "0.002")
        assert r.returncode == 2 and "one position [m] per point" in r.stderr and "Traceback" not in r.stderr
    finally:
        srv.stop()


def test_a_ctrl_c_an_import_swallowed_still_stops_serve_before_anything_starts(tmp_path, monkeypatch):
    """tools.cli remembers every SIGINT (INTERRUPTED): a KeyboardInterrupt that some
    library's import swallowed cannot make `nctf serve` go on and serve (the guard put
    in after a CI run's Ctrl-C 0.1 s after the start, then a service running for 20
    minutes; that run's likelier cause, SIGINT ignored from the start, is the test below)."""
    from controller.service.launcher import Launcher
    started = []
    monkeypatch.setattr(Launcher, "start_core", lambda self: started.append(1) or False)
    la = Launcher(str(sim_config(tmp_path)), log_file=str(tmp_path / "serve.log"), interrupted=lambda: True)
    assert la.run() == 130 and started == []
    assert not la.runtime_dir.exists()
    assert "stopped_before_start" in (tmp_path / "serve.log").read_text()
    # and the command line's handler remembers a KeyboardInterrupt even when it is caught
    import tools.cli as cli
    monkeypatch.setattr(cli, "INTERRUPTED", [])
    try:
        cli._on_sigint(signal.SIGINT, None)
    except KeyboardInterrupt:
        pass                                             # what a bare `except:` in an import does
    assert cli.interrupted()


def test_the_command_line_takes_sigint_also_when_it_came_ignored():
    """A shell without job control starts background commands with SIGINT ignored, and
    Python keeps it so; `nctf` installs its handler all the same (the launcher and
    `nctf design` install theirs once started: a Ctrl-C in the first second of a
    background `nctf serve` was otherwise lost, one a second later honoured). A handler
    of someone else's (an embedding program's) is left alone."""
    import tools.cli as cli
    before = signal.getsignal(signal.SIGINT)
    try:
        for inherited, ours in ((signal.SIG_IGN, True), (signal.default_int_handler, True), (lambda *a: None, False)):
            signal.signal(signal.SIGINT, inherited)
            assert cli.main(["--help"]) == 0
            assert (signal.getsignal(signal.SIGINT) is cli._on_sigint) == ours, inherited
    finally:
        signal.signal(signal.SIGINT, before)
