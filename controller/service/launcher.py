"""`nctf serve`: start the real-time core and the front-end as two processes with one
config, supervise them, give one exit code (docs/service.md, "Two processes").

- The client ports are checked first (one in use: exit 2, nothing started). Then the
  core starts (it configures the devices, under their locks, drivers/device_lock.py, and
  binds the channel in a private 0700 directory), then the front-end (it binds the
  client sockets).
- SIGTERM or SIGINT: the core is stopped first (it disables the amplifier with zero
  current and reports), then the front-end, which forwards the core's last lines.
- The front-end dies: the core holds the stage; the front-end is started again (at
  most `RESTARTS_PER_MINUTE` times a minute) and takes over.
- SIGHUP: forwarded to the front-end, which reads its keys and allow-list again.
- The core dies: the front-end reports `core_lost` to clients and exits; the exit code
  is the core's (non-zero).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from typing import Any

from config import resolve as resolve_config
from controller.service import channel as C

RESTARTS_PER_MINUTE = 5
STARTUP_STOP_S = 15        # a stop during start-up: the core's longest wait (an SDO boot) is shorter
EXIT_STARTUP = 2


class Launcher:
    def __init__(self, config: str, *, seconds: float = 0.0, command: str | None = None,
                 telemetry: str | None = None, log_file: str | None = None, realtime: bool = True,
                 interrupted: Any = lambda: False) -> None:
        self.config = str(resolve_config(config, missing_ok=True).resolve())  # a path or a bundled name
        self.seconds = seconds
        self.command = command
        self.telemetry = telemetry
        self.log_file = log_file
        self.realtime = realtime
        self.interrupted = interrupted       # a Ctrl-C before run() (tools.cli.interrupted)
        self.runtime_dir = C.private_dir(owner=True)
        self.stale_removed = C.remove_stale_dirs(self.runtime_dir.parent)   # left by a launcher killed with SIGKILL
        self.core: subprocess.Popen | None = None
        self.front: subprocess.Popen | None = None
        self.stop_signal = 0
        self.restarts: list[float] = []

    # -- logging (a few lines, the launcher's own) -------------------------------------------
    def _log(self, event: str, level: str = "info", **kw: Any) -> None:
        line = json.dumps({"event": event, "process": "launcher", "level": level, **kw})
        if self.log_file:
            with open(self.log_file, "a", encoding="utf-8") as f:
                f.write(line + "\n")
        else:
            print(line, file=sys.stderr, flush=True)

    # -- processes --------------------------------------------------------------------------
    def _common(self) -> list[str]:
        out = ["--config", self.config, "--runtime-dir", str(self.runtime_dir)]
        if self.log_file is not None:
            out += ["--log-file", self.log_file]
        return out

    def start_core(self) -> bool:
        cmd = [sys.executable, "-m", "controller.service.core", *self._common()]
        if self.seconds > 0:
            cmd += ["--seconds", repr(self.seconds)]
        if not self.realtime:
            cmd += ["--no-rt"]
        self.core = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=process_env(),
                                     preexec_fn=_ignore_sigint)
        line = self.core.stdout.readline() if self.core.stdout else ""
        if line.strip() != "ready":
            self.core.wait()
            return False
        return True

    def start_front(self) -> None:
        cmd = [sys.executable, "-m", "controller.service.frontend", *self._common()]
        if self.command:
            cmd += ["--command", self.command]
        if self.telemetry:
            cmd += ["--telemetry", self.telemetry]
        self.front = subprocess.Popen(cmd, env=process_env(), preexec_fn=_ignore_sigint)
        self._log("frontend_started", pid=self.front.pid)

    def _endpoint_taken(self) -> str:
        """A client endpoint another program holds ("" if free, or if the config does not
        load: the core then says why). Checked before the core configures any device: a
        second `nctf serve` used to configure the devices under the first one's loop and
        only then find its port taken (a review)."""
        try:
            from controller import deploy_config
            z = deploy_config.load(self.config).zmq
        except Exception:  # noqa: BLE001 - the core reports a bad config, with its key
            return ""
        import zmq
        ctx = zmq.Context()
        try:
            for name, ep in (("command", self.command or z.command), ("telemetry", self.telemetry or z.telemetry)):
                if not ep.startswith("tcp://") or ep.endswith(":*"):
                    continue
                s = ctx.socket(zmq.PUB)
                s.setsockopt(zmq.LINGER, 0)
                try:
                    s.bind(ep)
                except zmq.ZMQError as exc:
                    if exc.errno == zmq.EADDRINUSE:
                        return (f"the {name} endpoint {ep} is in use (another nctf serve, or another program: "
                                f"`ss -ltnp` shows which; or give --{name} another one)")
                finally:
                    s.close(0)
        finally:
            ctx.term()
        return ""

    def _on_signal(self, signum: int, frame: Any) -> None:  # noqa: ARG002
        self.stop_signal = signum
        core = self.core
        if core is not None and core.poll() is None and self.front is None:
            # still starting: it aborts its start-up (the drive left disabled). SIGTERM, also
            # for a Ctrl-C: the core ignores SIGINT until its handlers are in (_ignore_sigint),
            # and SIGTERM's default action before them ends it before it touched anything
            core.send_signal(signal.SIGTERM)
            # and never wait for it without bound: a core that has not ended its start-up
            # STARTUP_STOP_S later is killed (the drive's own watchdog then disables it)
            signal.signal(signal.SIGALRM, self._on_startup_stop_timeout)
            signal.alarm(STARTUP_STOP_S)

    def _on_startup_stop_timeout(self, signum: int, frame: Any) -> None:  # noqa: ARG002
        core = self.core
        if core is not None and core.poll() is None and self.front is None:
            self._log("core_killed", "error", detail=f"still starting {STARTUP_STOP_S} s after the stop request")
            core.kill()

    def _on_hup(self, signum: int, frame: Any) -> None:  # noqa: ARG002
        """SIGHUP (systemctl reload): the front-end reads its keys again; the core is not touched."""
        if self.front is not None and self.front.poll() is None:
            self.front.send_signal(signal.SIGHUP)

    # -- supervision ------------------------------------------------------------------------
    def run(self) -> int:
        signal.signal(signal.SIGTERM, self._on_signal)
        signal.signal(signal.SIGINT, self._on_signal)
        signal.signal(signal.SIGHUP, self._on_hup)
        if self.interrupted():
            # a Ctrl-C while this process started, that an import swallowed: nothing started yet
            self._log("stopped_before_start", signal="SIGINT")
            shutil.rmtree(self.runtime_dir, ignore_errors=True)
            return 130
        for d in self.stale_removed:
            self._log("stale_runtime_dir_removed", path=d)
        try:
            taken = self._endpoint_taken()
            if taken:
                print(f"nctf serve: {taken}; nothing started, no device touched", file=sys.stderr)
                return EXIT_STARTUP
            if not self.start_core():
                # a stop while starting: the core aborted its start-up (0), or our SIGTERM
                # ended it before its handlers were in (nothing touched yet)
                if self.stop_signal and self.core is not None and self.core.returncode in (0, -signal.SIGTERM):
                    self._log("stopped_during_startup", signal=signal.Signals(self.stop_signal).name)
                    return 0
                rc = self.core.returncode if self.core is not None else None
                return _shell_code(rc) if rc else EXIT_STARTUP
            self._log("core_started", pid=self.core.pid, runtime_dir=str(self.runtime_dir))
            self.start_front()
            return self._supervise()
        finally:
            for p in (self.core, self.front):
                if p is not None and p.poll() is None:
                    p.kill()
                    p.wait()
            shutil.rmtree(self.runtime_dir, ignore_errors=True)

    def _supervise(self) -> int:
        core, front = self.core, self.front
        assert core is not None and front is not None
        while True:
            if self.stop_signal:
                self._log("stopping", signal=signal.Signals(self.stop_signal).name)
                core.send_signal(self.stop_signal)       # the core reports the signal it was stopped by
                rc = _shell_code(_wait(core, 15.0))
                self._stop_front(5.0)
                return rc
            rc_core = core.poll()
            if rc_core is not None:
                rc_core = _shell_code(rc_core)
                if rc_core != 0:
                    self._log("core_exited", "error", exit_code=rc_core)     # an end nobody asked for
                    _wait(self.front, 5.0)          # it reports core_lost and exits by itself
                self._stop_front(5.0)
                return rc_core
            if self.front is not None and self.front.poll() is not None:
                rc_front = self.front.returncode
                now = time.monotonic()
                self.restarts = [t for t in self.restarts if now - t < 60.0]
                self._log("frontend_exited", "warning", exit_code=rc_front, restarts_last_minute=len(self.restarts))
                if len(self.restarts) >= RESTARTS_PER_MINUTE or rc_front == 2:
                    # it cannot bind, or keeps dying: stop the service safely
                    core.send_signal(signal.SIGTERM)
                    rc = _shell_code(_wait(core, 15.0))
                    return rc_front or rc or 1
                self.restarts.append(now)
                self.start_front()
            time.sleep(0.05)

    def _stop_front(self, timeout_s: float) -> None:
        if self.front is not None and self.front.poll() is None:
            self.front.send_signal(signal.SIGTERM)
            _wait(self.front, timeout_s)


#: numpy's BLAS would start a worker thread per CPU at import, before the process pins
#: itself ([rt] cpu, frontend_cpu), so one of them could run on the loop's CPU: neither
#: process needs a threaded BLAS (the core does no linear algebra after start-up, the
#: front-end's spline is banded), so both run single-threaded
SINGLE_THREADED_MATH = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def process_env() -> dict[str, str]:
    """The environment of the core and the front-end: ours, with single-threaded math
    libraries unless the user set them."""
    return {**SINGLE_THREADED_MATH, **os.environ}


def _ignore_sigint() -> None:
    """In the child before exec: a Ctrl-C reaches the whole process group, and a child
    still importing (before its own handlers) died of it with a KeyboardInterrupt
    traceback; the launcher forwards the stop itself, and the core installs its handlers
    before it touches a device (found by a review)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _shell_code(rc: int) -> int:
    """A child's return code as a shell gives it: killed by signal n -> 128 + n."""
    return 128 - rc if rc < 0 else rc


def _wait(p: subprocess.Popen | None, timeout_s: float) -> int:
    if p is None:
        return 0
    try:
        return p.wait(timeout_s)
    except subprocess.TimeoutExpired:
        p.kill()
        return p.wait()


def serve(config: str, **kw: Any) -> int:
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    os.environ[C.LAUNCHER_PID_ENV] = str(os.getpid())     # the children check they still have this parent
    return Launcher(config, **kw).run()
