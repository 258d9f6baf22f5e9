"""The real-time controller service (`nctf serve`): the loop of controller.loop under
the absolute-deadline clock of controller.rt, with the ZeroMQ command (ROUTER) and
telemetry (XPUB) endpoints of docs/protocol.md, the safety supervisor, structured logs
and a clean shutdown.

One Python thread does everything (architecture.md): wait for deadline k, run the tick
(read, reference, law, supervisor, write, record), then - after write(), outside the
critical section - publish a telemetry batch every `batch_ticks` ticks, handle at most
`commands_per_tick` requests polled without blocking, and emit events. Every exit path
(normal end, SIGINT/SIGTERM, an exception in the tick) goes through one finally block
that disables the amplifier with zero current and logs a `final_state` line.
"""

from __future__ import annotations

import math
import signal
import time
import traceback
from typing import Any

import zmq

from controller import logs
from controller import protocol as P
from controller.deploy_config import DeployConfig
from controller.loop import ControlLoop
from controller.recorder import FLAG_OVERRUN, Recorder
from controller.rt import RtClock, VirtualClock, schedule, setup_realtime, undo_realtime
from controller.supervisor import Supervisor
from controller.telemetry import TelemetryPublisher
from controller.trajectory import Buffered, Hold, Move, Sine, Step
from hal.errors import FAULT_NAMES, FAULT_NONE, HalError, LifecycleError
from hal.interfaces import ACTIVE, FAULT, Axis

EXIT_OK = 0
EXIT_TICK_EXCEPTION = 70   # EX_SOFTWARE


def build_laws(cfg: DeployConfig, log: Any) -> dict[str, Any]:
    """All laws of LAW_NAMES that the config makes available, built before the loop
    starts (a switch then only swaps a reference)."""
    from controller.laws.registry import LAW_NAMES, make_law, paper_design
    from controller.design_data import load_design
    from controller.laws.pddo import load_pddo_all

    design_path = cfg.resolve(cfg.loop.design)
    if design_path.exists():
        design = load_design(design_path)
        log.info("design", source="file", path=str(design_path))
    else:
        design = paper_design()
        log.warning("design", source="paper_design", detail=f"{design_path} does not exist; using paper_design()")
    pddo_path = cfg.resolve(cfg.loop.controllers)
    pddo = load_pddo_all(pddo_path) if pddo_path.exists() else {}
    if not pddo:
        log.warning("pddo_unavailable", detail=f"{pddo_path} does not exist")
    laws = {}
    for name in LAW_NAMES:
        if name.startswith("pddo") and name not in pddo:
            continue
        laws[name] = make_law(name, design=design, pddo=pddo, period_s=cfg.loop.period_s,
                              current_limit_a=cfg.limits.current_clamp_a)
    return laws


def build_feedforward(cfg: DeployConfig, log: Any):
    """The feedforward of the design file's [feedforward] table (None if it has none;
    an error if the deployment asks for it then) and the acceptance check built on the
    same identified plant (controller.feasibility)."""
    from controller.design_data import load_design
    from controller.feasibility import Feasibility
    from controller.feedforward import Feedforward, load_feedforward
    path = cfg.resolve(cfg.loop.design)
    ffd = load_feedforward(path) if path.exists() else None
    if ffd is None and cfg.loop.feedforward:
        raise HalError(f"{cfg.path} [loop] feedforward = true, but the design file {path} has no [feedforward] "
                       "table (re-run nctf design)")
    gain = ffd.gain_m_per_s2_per_a if ffd else (load_design(path).gain_m_per_s2_per_a if path.exists() else 6.12 / 10.5)
    feas = Feasibility.from_design(gain, ffd, cfg.limits.current_clamp_a, cfg.commands.current_fraction)
    ff = Feedforward(ffd, cfg.loop.period_s) if ffd is not None else None
    log.info("feedforward", available=ff is not None, enabled=bool(cfg.loop.feedforward), check=feas.source)
    return ff, feas


def build_axis(cfg: DeployConfig) -> Axis:
    from hal.registry import make_axis
    if cfg.loop.backend == "sim":
        return make_axis("sim", cfg.stage_table, seed=cfg.loop.seed)
    return make_axis("hw", cfg.hw_table, where=f"{cfg.hw_path} [hw]")


class Service:
    """Build with a DeployConfig; `run()` until stopped. `clock` defaults to the real
    RtClock; tests pass a VirtualClock (then no real-time set-up is attempted).
    `bind=False` runs without sockets (commands through `handle_raw`)."""

    def __init__(self, cfg: DeployConfig, *, clock: RtClock | VirtualClock | None = None,
                 axis: Axis | None = None, laws: dict[str, Any] | None = None, bind: bool = True,
                 realtime: bool | None = None, log: Any = None) -> None:
        self.cfg = cfg
        self.log = log if log is not None else logs.get("nctf.service")
        self.period_s = cfg.loop.period_s
        self.period_ns = int(round(cfg.loop.period_s * 1e9))
        self.clock = clock if clock is not None else RtClock(cfg.rt.spin_s)
        self.realtime = isinstance(self.clock, RtClock) if realtime is None else realtime
        self.axis = axis if axis is not None else build_axis(cfg)
        self.axis.configure(self.period_s)
        self.laws = laws if laws is not None else build_laws(cfg, self.log)
        if cfg.loop.controller not in self.laws:
            raise HalError(f"controller {cfg.loop.controller!r} is not available; have {sorted(self.laws)}")
        from controller.trajectory import Reference
        self.reference = Reference(0.0)
        self.supervisor = Supervisor(self.axis, cfg.limits, cfg.rt.overrun_fault_count, cfg.rt.overrun_window_s)
        self.batch_ticks = cfg.zmq.batch_ticks
        self.recorder = Recorder(self.batch_ticks * cfg.zmq.ring_batches)
        self.loop = ControlLoop(self.axis, self.laws[cfg.loop.controller], self.reference, self.supervisor,
                                self.recorder, self.period_s)
        ff, self.feasibility = build_feedforward(cfg, self.log)
        self.loop.set_feedforward(ff, bool(cfg.loop.feedforward) and ff is not None)
        lim, cl = cfg.limits, cfg.commands
        self.ranges = P.Ranges(
            soft_travel_m=lim.soft_travel_m, period_s=self.period_s, v_max_m_per_s=cl.v_max_m_per_s,
            a_max_m_per_s2=cl.a_max_m_per_s2, j_max_m_per_s3=cl.j_max_m_per_s3,
            sine_amplitude_m=cl.sine_amplitude_m, sine_frequency_hz=cl.sine_frequency_hz,
            sine_cycles_max=cl.sine_cycles_max, trajectory_points_max=cl.trajectory_points_max,
            trajectory_dt_max_s=cl.trajectory_dt_max_s)
        self.stop_requested = False
        self.stop_reason = ""
        self.exit_code = EXIT_OK
        self.rt_report: list[dict[str, Any]] = []
        # accounting
        self.ticks_run = 0
        self._k_next = 0              # index of the next deadline
        self._t0_ns: int | None = None  # clock time of deadline 0
        self.skipped_ticks = 0
        self.batch_start = 0          # recorder count at the start of the open batch
        self.batches_local = 0        # batches closed (published or not)
        self.requests = 0
        self.started_unix_s = time.time()
        self._last_state = ("", FAULT_NONE)
        self._summary_overruns = 0
        self._summary_skipped = 0
        self._summary_late_max_s = 0.0
        self.late_max_s = 0.0
        self.compute_max_s = 0.0
        # sockets
        self.ctx: zmq.Context | None = None
        self.cmd: zmq.Socket | None = None
        self.pub: TelemetryPublisher | None = None
        if bind:
            self._bind()

    # -- sockets ----------------------------------------------------------------------------
    def _bind(self) -> None:
        z = self.cfg.zmq
        self.ctx = zmq.Context(io_threads=1)
        cmd = self.ctx.socket(zmq.ROUTER)
        cmd.setsockopt(zmq.LINGER, 0)
        cmd.setsockopt(zmq.SNDHWM, 1000)
        cmd.setsockopt(zmq.RCVHWM, 1000)
        cmd.setsockopt(zmq.MAXMSGSIZE, 4 * z.max_request_bytes)  # beyond this the peer is dropped
        cmd.setsockopt(zmq.ROUTER_MANDATORY, 0)
        cmd.bind(z.command)
        self.cmd = cmd
        self.pub = TelemetryPublisher(self.ctx, z.telemetry, z.telemetry_hwm)
        self.command_endpoint = cmd.getsockopt_string(zmq.LAST_ENDPOINT)
        self.telemetry_endpoint = self.pub.endpoint

    def _close_sockets(self) -> None:
        if self.cmd is not None:
            self.cmd.close(0)
        if self.pub is not None:
            self.pub.socket.setsockopt(zmq.LINGER, 500)  # let the last batches go out
            self.pub.socket.close()
        if self.ctx is not None:
            self.ctx.term()
        self.cmd = self.pub = self.ctx = None

    # -- state ------------------------------------------------------------------------------
    @property
    def state(self) -> str:
        if self.supervisor.fault_code != FAULT_NONE or self.axis.state == FAULT:
            return "fault"
        return "active" if self.axis.state == ACTIVE else "inactive"

    def law_name(self) -> str:
        for name, law in self.laws.items():
            if law is self.loop.law:
                return name
        return getattr(self.loop.law, "name", "?")

    def status(self) -> dict[str, Any]:
        sup = self.supervisor
        code = sup.fault_code if sup.fault_code != FAULT_NONE else self.axis.fault_code
        pub = self.pub
        seg = self.reference.segment
        t_next = (self.loop.k + 1) * self.period_s
        out = {
            "state": self.state, "axis_state": self.axis.state, "backend": self.cfg.loop.backend,
            "controller": self.law_name(), "controllers": sorted(self.laws),
            "feedforward": self.loop.feedforward_on, "feedforward_available": self.loop.feedforward is not None,
            "x": self.loop.x_m, "xr": self.loop.xr_m, "e": self.loop.xr_m - self.loop.x_m, "i": self.loop.current_a,
            "fault": FAULT_NAMES.get(code, str(code)),
            "fault_detail": sup.fault_detail or self.axis.fault_detail,
            "tick": self.loop.k, "t": self.loop.k * self.period_s, "period_s": self.period_s,
            "ticks_run": self.ticks_run, "overruns": sup.overruns, "skipped_ticks": self.skipped_ticks,
            "late_max_s": self.late_max_s, "compute_max_s": self.compute_max_s,
            "trajectory": type(seg).__name__.lower(), "trajectory_done": bool(seg.done(t_next)),
            "batch_ticks": self.batch_ticks, "batches": self.batches_local,
            "batches_sent": pub.sent[P.TOPIC_TLM] if pub else 0,
            "batches_dropped": pub.dropped[P.TOPIC_TLM] if pub else 0,
            "events_dropped": pub.dropped[P.TOPIC_EVT] if pub else 0,
            "status_dropped": pub.dropped[P.TOPIC_STA] if pub else 0,
            "requests": self.requests,
            "uptime_s": time.time() - self.started_unix_s,
            "rt": {r["step"]: r["applied"] for r in self.rt_report},
        }
        return out

    def _event(self, kind: str, **fields: Any) -> None:
        if self.pub is not None:
            self.pub.event(kind, self.loop.k * self.period_s, tick=self.loop.k, **fields)

    def _check_state_change(self) -> None:
        st = (self.state, self.supervisor.fault_code)
        if st == self._last_state:
            return
        old = self._last_state
        self._last_state = st
        sup = self.supervisor
        if st[1] != FAULT_NONE and old[1] == FAULT_NONE:
            # a fault tripped in the tick: the reference stops where the stage is
            self.reference.hold(self.loop.x_m)
            name = FAULT_NAMES.get(st[1], str(st[1]))
            self.log.warning("fault", fault=name, detail=sup.fault_detail, tick=self.loop.k, x_m=self.loop.x_m,
                             xr_m=self.loop.xr_m, axis_state=self.axis.state)
            self._event("fault", fault=name, detail=sup.fault_detail, x=self.loop.x_m, xr=self.loop.xr_m)
        self.log.info("state", state=st[0], previous=old[0] or None, fault=FAULT_NAMES.get(st[1], str(st[1])),
                      tick=self.loop.k)
        self._event("state", state=st[0], previous=old[0], fault=FAULT_NAMES.get(st[1], str(st[1])))

    # -- commands -----------------------------------------------------------------------------
    def handle_raw(self, raw: bytes) -> dict[str, Any]:
        """One request (bytes) -> the reply map. Never raises; never changes anything
        unless the request is valid and allowed now."""
        self.requests += 1
        rid = None
        try:
            obj = P.decode_request(raw, self.cfg.zmq.max_request_bytes)
            rid = P.request_id(obj)
            req = P.validate(obj, self.ranges)
            result = self.execute(req)
        except P.ProtocolError as exc:
            self.log.info("command_refused", code=exc.code, message=exc.message, id=rid)
            return P.error_reply(rid, exc.code, exc.message)
        except Exception as exc:  # noqa: BLE001 - a bug: report it, keep the loop running safely
            self.log.error("command_internal_error", id=rid, error=repr(exc), traceback=traceback.format_exc())
            return P.error_reply(rid, P.INTERNAL, f"{type(exc).__name__}: {exc}")
        return P.ok_reply(rid, result)

    def _need_active(self, cmd: str) -> None:
        st = self.state
        if st != "active":
            raise P.ProtocolError(P.WRONG_STATE, f"{cmd!r} needs state active, state is {st}"
                                  + (" (reset, then enable)" if st == "fault" else " (enable first)"))

    def execute(self, req: P.Request) -> dict[str, Any]:
        cmd, a = req.cmd, req.args
        loop, ref = self.loop, self.reference
        t_next = (loop.k + 1) * self.period_s
        if cmd == "ping":
            return {"time_s": time.time(), "monotonic_s": time.monotonic(), "tick": loop.k}
        if cmd == "status":
            return self.status()
        result: dict[str, Any] = {}
        if cmd == "enable":
            st = self.state
            if st == "fault":
                raise P.ProtocolError(P.WRONG_STATE, f"latched fault {self.status()['fault']!r}: reset first")
            if st == "active":
                result = {"already": True}
            else:
                try:
                    loop.enable()
                except LifecycleError as exc:
                    raise P.ProtocolError(P.WRONG_STATE, str(exc)) from None
        elif cmd == "disable":
            loop.disable()
        elif cmd == "estop":
            self.supervisor.estop()
            ref.hold(loop.x_m)
        elif cmd == "reset":
            if self.state != "fault":
                result = {"already": True}
            else:
                why = self.supervisor.cause_persists()
                if not self.supervisor.reset():
                    why = why or f"the axis reports its cause persists: {self.axis.fault_detail or 'fault'}"
                    raise P.ProtocolError(P.WRONG_STATE, f"cannot reset: {why}")
                ref.hold(loop.x_m)
        elif cmd == "hold":
            ref.hold(ref.last_m)
            result = {"xr": ref.last_m}
        elif cmd == "step":
            self._need_active(cmd)
            jump = abs(a["target"] - loop.x_m)
            fe = self.cfg.limits.following_error_m
            if jump >= fe:   # the supervisor would trip on the step's first tick
                raise P.ProtocolError(P.OUT_OF_RANGE, f"a step of {jump * 1e3:.3f} mm from the present position "
                                                      f"exceeds the following-error limit {fe * 1e3:.3f} mm; "
                                                      f"use move, or raise [limits] following_error_m")
            ref.set(Step(ref.last_m, a["target"], t_next))
            result = {"t0": t_next, "k0": loop.k + 1}
        elif cmd == "move":
            self._need_active(cmd)
            seg = Move(ref.last_m, a["target"], a["v_max"], a["a_max"], t_next)
            why = self.feasibility.check_move(seg.v, seg.a)
            if why:
                raise P.ProtocolError(P.OUT_OF_RANGE, why)
            ref.set(seg)
            result = {"duration_s": seg.duration_s, "t0": t_next, "jerk_limited": False}
        elif cmd == "sine":
            self._need_active(cmd)
            off = a.get("offset", ref.last_m)
            s = self.ranges.soft_travel_m
            if abs(off) + a["amplitude"] > s:
                raise P.ProtocolError(P.OUT_OF_RANGE, f"offset {off!r} m +- amplitude {a['amplitude']!r} m "
                                                      f"leaves the soft travel +-{s} m")
            why = self.feasibility.check_sine(a["amplitude"], a["frequency"])
            if why:
                raise P.ProtocolError(P.OUT_OF_RANGE, why)
            ref.set(Sine(off, a["amplitude"], a["frequency"], t_next, a.get("cycles", 0.0)))
            result = {"t0": t_next, "offset": off}
        elif cmd == "trajectory":
            self._need_active(cmd)
            seg = Buffered(a["points"], a["dt"], t_next)
            why = self.feasibility.check_spline(seg.c1, seg.c2, seg.c3, seg.dt_s)
            if why:
                raise P.ProtocolError(P.OUT_OF_RANGE, why)
            ref.set(seg)
            result = {"t0": t_next, "duration_s": seg.n_last * seg.dt_s}
        elif cmd == "controller":
            name = a["name"]
            if name not in self.laws:
                raise P.ProtocolError(P.WRONG_STATE, f"controller {name!r} is not configured on this service "
                                                     f"(have {', '.join(sorted(self.laws))})")
            ff_want = a.get("feedforward", loop.feedforward_on)
            if ff_want and loop.feedforward is None:
                raise P.ProtocolError(P.WRONG_STATE, "no feedforward on this service: the design file has no "
                                                     "[feedforward] table (re-run nctf design)")
            if self.laws[name] is not loop.law or ff_want != loop.feedforward_on:
                if self.state == "active":
                    still = ref.segment.done(t_next) and abs(loop.xr_m - loop.x_m) <= self.cfg.loop.switch_error_m
                    if not still:
                        raise P.ProtocolError(P.WRONG_STATE, "controller switch needs the stage inactive or holding "
                                              f"still (reference at rest, |e| <= {self.cfg.loop.switch_error_m} m)")
                loop.set_law(self.laws[name])
                loop.set_feedforward(loop.feedforward, ff_want)
            result = {"controller": name, "feedforward": loop.feedforward_on}
        self.log.info("command", cmd=cmd, id=req.id, **_loggable(a))
        self._event("command", cmd=cmd, id=req.id, **_loggable(a))
        self._check_state_change()
        return result

    def _poll_commands(self) -> None:
        cmd = self.cmd
        for _ in range(self.cfg.zmq.commands_per_tick):
            try:
                frames = cmd.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return
            if len(frames) == 3 and frames[1] == b"":       # REQ client: [id, "", payload]
                env, raw = frames[:2], frames[2]
            elif len(frames) == 2:                          # DEALER client: [id, payload]
                env, raw = frames[:1], frames[1]
            else:
                env, raw = frames[:1], None
            if raw is None:
                reply = P.error_reply(None, P.BAD_REQUEST, "a request is one msgpack frame")
            else:
                reply = self.handle_raw(raw)
            try:
                cmd.send_multipart(env + [P.pack(reply)], zmq.NOBLOCK)
            except zmq.ZMQError:
                pass  # the client is gone or stalled: never block the loop for it

    # -- the real-time loop ------------------------------------------------------------------
    def request_stop(self, reason: str) -> None:
        self.stop_requested = True
        self.stop_reason = reason

    def _on_signal(self, signum: int, frame: Any) -> None:  # noqa: ARG002
        self.stop_requested = True
        self.stop_reason = signal.Signals(signum).name

    def install_signal_handlers(self) -> None:
        signal.signal(signal.SIGTERM, self._on_signal)
        signal.signal(signal.SIGINT, self._on_signal)

    def run(self, max_ticks: int | None = None, seconds: float | None = None) -> int:
        """Run until stopped (signal, request_stop, max_ticks or seconds). Returns the
        process exit code. The amplifier is disabled with zero current on every path."""
        log = self.log
        try:
            log.info("service_start", config=self.cfg.path, backend=self.cfg.loop.backend,
                     period_s=self.period_s, controller=self.law_name(), batch_ticks=self.batch_ticks,
                     command=getattr(self, "command_endpoint", None),
                     telemetry=getattr(self, "telemetry_endpoint", None),
                     clock=type(self.clock).__name__)
            if self.realtime:
                rt = self.cfg.rt
                self.rt_report = setup_realtime(rt.fifo_priority, rt.cpu, rt.mlockall, rt.gc_freeze)
                for r in self.rt_report:
                    (log.info if r["applied"] else log.warning)("rt_setup", **r)
            if seconds is not None and seconds > 0:
                n = int(math.ceil(seconds / self.period_s))
                max_ticks = n if max_ticks is None else min(max_ticks, n)
            log.info("listening", command=getattr(self, "command_endpoint", None),
                     telemetry=getattr(self, "telemetry_endpoint", None))
            self._check_state_change()
            self._loop(max_ticks)
        except BaseException as exc:  # noqa: BLE001 - the safe state first, then report
            self.supervisor.internal()
            self.exit_code = EXIT_TICK_EXCEPTION
            self.stop_reason = f"exception: {type(exc).__name__}: {exc}"
            log.error("tick_exception", error=repr(exc), traceback=traceback.format_exc(), tick=self.loop.k)
        finally:
            self._shutdown()
        return self.exit_code

    def _loop(self, max_ticks: int | None) -> None:
        clock = self.clock
        wait = clock.wait_until
        now_ns = clock.now_ns
        T = self.period_ns
        period_s = self.period_s
        rec = self.recorder
        cap = rec.capacity
        comp_arr = rec.arrays["compute"]
        flags_arr = rec.arrays["flags"]
        tick = self.loop.tick
        sup = self.supervisor
        B = self.batch_ticks
        cmd_sock = self.cmd
        pub = self.pub
        sta_every = max(1, int(round(1.0 / (self.cfg.zmq.status_hz * period_s))))
        summary_every = max(1, int(round(self.cfg.rt.overrun_summary_s / period_s)))
        POLLIN = zmq.POLLIN
        EVENTS = zmq.EVENTS
        limit = max_ticks if max_ticks is not None else -1
        late_max = self.late_max_s
        comp_max = self.compute_max_s
        if self._t0_ns is None:
            self._t0_ns = now_ns() + T
        t0 = self._t0_ns
        k = self._k_next
        n_run = self.ticks_run
        if limit >= 0:
            limit += n_run
        while not self.stop_requested and n_run != limit:
            deadline = t0 + k * T
            now = wait(deadline)
            # -- critical section: overrun policy, the tick ---------------------------
            skipped = 0
            if now - deadline >= T:           # its whole period has passed: skip, do not burst
                k, skipped = schedule(k, now, t0, T)
                deadline = t0 + k * T
                sup.note_overrun(k * period_s)
            late_s = (now - deadline) * 1e-9
            tick(k, late_s, 0.0)
            c_s = (now_ns() - now) * 1e-9
            j = (rec.count - 1) % cap
            comp_arr[j] = c_s
            # -- after write(): bookkeeping, telemetry, commands ------------------------
            if skipped:
                flags_arr[j] = int(flags_arr[j]) | FLAG_OVERRUN
                self.skipped_ticks += skipped
                self._summary_overruns += 1
                self._summary_skipped += skipped
            if late_s > late_max:
                late_max = late_s
                self.late_max_s = late_s
            if c_s > comp_max:
                comp_max = c_s
                self.compute_max_s = c_s
            if late_s > self._summary_late_max_s:
                self._summary_late_max_s = late_s
            k += 1
            n_run += 1
            self.ticks_run = n_run
            self._k_next = k
            if sup.fault_code != self._last_state[1]:
                self._check_state_change()
            if rec.count - self.batch_start >= B:
                self._close_batch(B)
            if cmd_sock is not None and cmd_sock.getsockopt(EVENTS) & POLLIN:
                self._poll_commands()
            if n_run % sta_every == 0 and pub is not None:
                pub.drain_subscriptions()
                pub.status(self.status())
            if n_run % summary_every == 0 and self._summary_overruns:
                self._overrun_summary()

    def rebase_clock(self) -> None:
        """Make the next tick due one period from now, keeping the tick index (after
        the loop was paused on purpose, e.g. by the benchmark; not an overrun)."""
        self._t0_ns = self.clock.now_ns() + self.period_ns - self._k_next * self.period_ns

    def run_ticks(self, n: int) -> None:
        """Run n more ticks without shutting down (tests, under a VirtualClock)."""
        self.stop_requested = False
        self._loop(n)

    def _close_batch(self, n: int) -> None:
        rec = self.recorder
        start = self.batch_start % rec.capacity
        self.batches_local += 1
        if self.pub is not None:
            k0 = int(rec.arrays["k"][start])
            self.pub.batch(k0, n, self.period_s, rec.arrays, start)
        self.batch_start += n

    def _overrun_summary(self) -> None:
        self.log.warning("overruns", count=self._summary_overruns, skipped_ticks=self._summary_skipped,
                         late_max_s=self._summary_late_max_s, total=self.supervisor.overruns,
                         window_s=self.cfg.rt.overrun_summary_s)
        self._event("overruns", count=self._summary_overruns, skipped_ticks=self._summary_skipped,
                    late_max_s=self._summary_late_max_s, total=self.supervisor.overruns)
        self._summary_overruns = 0
        self._summary_skipped = 0
        self._summary_late_max_s = 0.0

    def _shutdown(self) -> None:
        """Every exit path: amplifier off with zero current first, then reports."""
        axis = self.axis
        axis.disable()
        self.loop.current_a = 0.0
        if self.realtime:
            undo_realtime()
        log = self.log
        try:
            rest = self.recorder.count - self.batch_start
            if rest > 0:
                self._close_batch(rest)   # every tick run is in exactly one batch
            if self._summary_overruns:
                self._overrun_summary()
            self._check_state_change()
            st = self.status()
            self._event("shutdown", reason=self.stop_reason or "normal", exit_code=self.exit_code)
            if self.pub is not None:
                self.pub.status(st)
        except Exception as exc:  # noqa: BLE001 - reporting must not block the shutdown
            log.error("shutdown_report_failed", error=repr(exc))
            st = {}
        final = {"axis_state": axis.state, "commanded_current_a": self.loop.current_a,
                 "fault": st.get("fault"), "ticks_run": self.ticks_run, "overruns": self.supervisor.overruns,
                 "skipped_ticks": self.skipped_ticks, "batches": self.batches_local,
                 "batches_dropped": st.get("batches_dropped"), "reason": self.stop_reason or "normal",
                 "exit_code": self.exit_code}
        stage = getattr(axis, "stage", None)
        if stage is not None and hasattr(stage, "applied_current_a"):
            final["applied_current_a"] = stage.applied_current_a   # what the emulated coil carries
        try:
            axis.close()
        except Exception as exc:  # noqa: BLE001
            log.error("axis_close_failed", error=repr(exc))
        final["axis_state_after_close"] = axis.state
        log.info("final_state", **final)
        self._close_sockets()


def _loggable(args: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in args.items():
        if isinstance(v, list):
            out[f"{k}_n"] = len(v)
        else:
            out[k] = v
    return out


def serve(cfg: DeployConfig, seconds: float | None = None, realtime: bool = True) -> int:
    svc = Service(cfg, realtime=realtime)
    svc.install_signal_handlers()
    return svc.run(seconds=seconds)


