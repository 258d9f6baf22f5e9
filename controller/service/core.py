"""The real-time core of the controller service: the loop of controller.loop.tick under
the absolute-deadline clock of controller.rt.clock, the safety supervisor, and a bounded,
never-blocking channel to the front-end (controller.service.frontend), which owns every
socket that faces clients (docs/service.md, "Two processes").

Per period, after write() and outside the critical section, the core closes a
telemetry batch every `batch_ticks` ticks and hands it to the channel (NOBLOCK), and
executes at most `commands_per_tick` requests that the front-end has already decoded
and validated; each costs O(1) (a trajectory's points arrive packed). Every exit path
(normal end, SIGINT/SIGTERM, an exception) goes through one finally block that
disables the amplifier with zero current and logs a `final_state` line.

`Service` without a channel runs in-process (tests, benchmarks): `handle_raw` then
does the front-end's decoding and validation itself.
"""

from __future__ import annotations

import math
import os
import signal
import time
import traceback
from typing import Any

from controller.deploy_config import DeployConfig, build_axis
from controller.loop.recorder import FLAG_CODE_MASK, FLAG_CODE_SHIFT, FLAG_OVERRUN, Recorder
from controller.loop.supervisor import Supervisor
from controller.loop.tick import ControlLoop
from controller.loop.trajectory import Buffered, Move, Sine, Step, Stop, spline_coefficients, stop_deceleration
from controller.rt.clock import RtClock, VirtualClock, schedule
from controller.rt.setup import setup_realtime, undo_realtime
from controller.service.build import build_feedforward, build_laws, design_source, ranges_of
from controller.service.channel import ESTOP_RESERVE, K_REQ, CoreChannel
from controller.service.slots import SlotError
from controller.service import logs
from controller.service import protocol as P
from hal.errors import FAULT_NAMES, FAULT_NONE, FAULT_STALL, ConfigError, HalError, LifecycleError
from hal.interfaces import ACTIVE, FAULT, Axis

#: what an overrun came from (Service._note_cause)
OVERRUN_CAUSES = ("wake", "read", "tick", "after")
# after-phase work (telemetry batch, status, commands) waits for the next period when this
# one has less than half of it left, at most this many periods in a row (_loop)
MAX_DEFER_PERIODS = 8

EXIT_OK = 0
EXIT_TICK_EXCEPTION = 70   # EX_SOFTWARE


class Service:
    """Build with a DeployConfig; `run()` until stopped. `clock` defaults to the real
    RtClock; tests pass a VirtualClock (then no real-time set-up is attempted).
    Without a `channel` the core runs in-process (commands through `handle_raw`)."""

    def __init__(self, cfg: DeployConfig, *, clock: RtClock | VirtualClock | None = None,
                 axis: Axis | None = None, laws: dict[str, Any] | None = None,
                 channel: CoreChannel | None = None, realtime: bool | None = None, log: Any = None) -> None:
        self.cfg = cfg
        self.log = log if log is not None else logs.get("nctf.service")
        self.period_s = cfg.loop.period_s
        self.period_ns = int(round(cfg.loop.period_s * 1e9))
        self.clock = clock if clock is not None else RtClock(cfg.rt.spin_s)
        self._spin_ns = self.clock.spin_ns     # applied while active (_check_state_change)
        self.clock.spin_ns = 0                 # it starts inactive
        self.realtime = isinstance(self.clock, RtClock) if realtime is None else realtime
        self.axis = axis if axis is not None else build_axis(cfg)
        amp_cfg = getattr(getattr(self.axis, "cfg", None), "amplifier", None)
        wd = getattr(amp_cfg, "watchdog_timeout_s", None)
        if wd is not None and cfg.rt.max_stall_s >= wd:
            # the service must call a stall a fault (with its reason) before the drive's
            # own watchdog cuts the output without one (issue 11: below the watchdog)
            raise ConfigError(f"{cfg.path}: [rt] max_stall_s = {cfg.rt.max_stall_s:g} s is not below the drive's "
                              f"watchdog, [hw.amplifier] watchdog_timeout_s = {wd:g} s")
        self.axis.configure(self.period_s)
        describe = getattr(self.axis, "describe", None)
        if describe is not None:          # the devices' start-up report (docs/deploy.md): what was checked
            d = describe()
            self.log.info("devices_configured", **{k: v for k, v in d.items() if k != "drive"})
            for line in d.get("drive") or ():
                self.log.info("drive_report", line=line)
        self.laws = laws if laws is not None else build_laws(cfg, self.log)
        self.design_info = design_source(cfg)
        if cfg.loop.controller not in self.laws:
            raise HalError(f"controller {cfg.loop.controller!r} is not available; have {sorted(self.laws)}")
        from controller.loop.trajectory import Reference
        self.reference = Reference(0.0)
        self.supervisor = Supervisor(self.axis, cfg.limits, cfg.rt.overrun_fault_count, cfg.rt.overrun_window_s,
                                     cfg.rt.overrun_fault)
        self.batch_ticks = cfg.zmq.batch_ticks
        self.recorder = Recorder(self.batch_ticks * cfg.zmq.ring_batches)
        self.loop = ControlLoop(self.axis, self.laws[cfg.loop.controller], self.reference, self.supervisor,
                                self.recorder, self.period_s)
        self.loop.now_ns = self.clock.now_ns      # read_ns on the loop's own clock (virtual in tests)
        ff, self.feasibility = build_feedforward(cfg, self.log)
        self.loop.set_feedforward(ff, bool(cfg.loop.feedforward) and ff is not None)
        self.ranges = ranges_of(cfg)
        self.in_loop = False          # True while _loop runs (the core's log lines then go to the channel)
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
        self.max_stall_ticks = max(1, int(cfg.rt.max_stall_s / self.period_s))
        self.loop.max_blind_periods = self.max_stall_ticks   # stale positions: the same limit in time
        self.stalls = 0
        self.deferred_periods = 0     # periods whose after-phase waited for the next (_loop)
        self.wake_late_max_ns = 0     # the latest wake-up seen, before the skip [ns]
        # what each overrun came from (status "overrun_causes"): cause -> [overruns,
        # skipped periods, longest part ns]; see _note_cause
        self.overrun_causes: dict[str, list[int]] = {c: [0, 0, 0] for c in OVERRUN_CAUSES}
        self._device_counters = getattr(self.axis, "counters", None)   # hw: bad frames, missed TPDO1s
        # the channel to the front-end (None: in-process)
        self.channel = channel
        self.slot_tag_seen = 0                            # the tag of the last slot request (SlotBook)
        self.frontend_timeout_ns = int(cfg.rt.frontend_timeout_s * 1e9)
        self._frontend_seen_ns = 0
        self.frontend_connected = False
        self.frontend_losses = 0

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
        ch = self.channel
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
            # for the front-end (controller.service.slots.SlotBook); not in a client's status
            "slots": {"playing": getattr(seg, "slot", -1), "tag_seen": self.slot_tag_seen},
            "batch_ticks": self.batch_ticks, "batches": self.batches_local,
            "batches_sent": ch.sent[b"tlm"] if ch else 0,
            "batches_dropped": ch.dropped[b"tlm"] if ch else 0,       # by the core-to-front-end channel
            "events_dropped": ch.dropped[b"evt"] if ch else 0,
            "status_dropped": ch.dropped[b"sta"] if ch else 0,
            "logs_dropped": ch.dropped[b"log"] if ch else 0,
            "overrun_causes": {c: list(v) for c, v in self.overrun_causes.items()},
            "device_counters": self._device_counters() if self._device_counters is not None else {},
            "stale_ticks": self.loop.stale_ticks,
            "stalls": self.stalls, "deferred_periods": self.deferred_periods, "wake_late_max_s": self.wake_late_max_ns * 1e-9, "frontend_connected": self.frontend_connected,
            "frontend_losses": self.frontend_losses,
            "requests": self.requests,
            "uptime_s": time.time() - self.started_unix_s,
            "rt": {r["step"]: r["applied"] for r in self.rt_report},
            "design": self.design_info,
        }
        return out

    def _event(self, kind: str, **fields: Any) -> None:
        if self.channel is not None:
            self.channel.send_event({"kind": kind, "t": self.loop.k * self.period_s, "tick": self.loop.k, **fields})

    def _check_state_change(self) -> None:
        st = (self.state, self.supervisor.fault_code)
        if st == self._last_state:
            return
        old = self._last_state
        self._last_state = st
        # the spin before each deadline only while the loop controls: inactive or
        # faulted, a late wake-up moves nothing, and the spin cost half a CPU for it
        self.clock.spin_ns = self._spin_ns if st[0] == "active" else 0
        sup = self.supervisor
        if st[1] != FAULT_NONE and old[1] == FAULT_NONE:
            # a fault tripped in the tick: the reference stops where the stage is
            self.reference.hold(self.loop.x_m)
            sup.fault_detail = sup.describe()       # the tick's constant text, now with its numbers
            name = FAULT_NAMES.get(st[1], str(st[1]))
            err = self.loop.error
            if err is not None:
                self.loop.error = None
                self.log.error("tick_exception", error=repr(err), tick=self.loop.k,
                               traceback="".join(traceback.format_exception(err)))
            self.log.warning("fault", fault=name, detail=sup.fault_detail, tick=self.loop.k, x_m=self.loop.x_m,
                             xr_m=self.loop.xr_m, axis_state=self.axis.state)
            self._event("fault", fault=name, detail=sup.fault_detail, x=self.loop.x_m, xr=self.loop.xr_m)
        self.log.info("state", state=st[0], previous=old[0] or None, fault=FAULT_NAMES.get(st[1], str(st[1])),
                      tick=self.loop.k)
        self._event("state", state=st[0], previous=old[0], fault=FAULT_NAMES.get(st[1], str(st[1])))

    # -- commands -----------------------------------------------------------------------------
    def handle_raw(self, raw: bytes) -> dict[str, Any]:
        """One request (bytes) -> the reply map, in-process: the front-end's decoding
        and validation (protocol.validate_raw), then `execute_request`.
        Never raises; never changes anything unless the request is valid and allowed now."""
        rid = None
        try:
            rid, req = P.validate_raw(raw, self.cfg.zmq.max_request_bytes, self.ranges, self.state)
        except P.ProtocolError as exc:
            rid = getattr(exc, "rid", None)
            self.requests += 1
            self.log.info("command_refused", code=exc.code, message=exc.message, id=rid)
            return P.error_reply(rid, exc.code, exc.message)
        return self.execute_request(req)

    def execute_request(self, req: P.Request) -> dict[str, Any]:
        """A validated request -> the reply map. Never raises."""
        self.requests += 1
        try:
            result = self.execute(req)
        except P.ProtocolError as exc:
            self.log.info("command_refused", code=exc.code, message=exc.message, id=req.id)
            return P.error_reply(req.id, exc.code, exc.message)
        except Exception as exc:  # noqa: BLE001 - a bug: report it, keep the loop running safely
            self.log.error("command_internal_error", id=req.id, error=repr(exc), traceback=traceback.format_exc())
            return P.error_reply(req.id, P.INTERNAL, f"{type(exc).__name__}: {exc}")
        return P.ok_reply(req.id, result)

    def _check_jump(self, what: str, first_m: float) -> None:
        """Accepted means executable: the first reference of a motion may differ from
        the present position by less than the following-error limit (the supervisor
        would trip on the first tick otherwise)."""
        jump = abs(first_m - self.loop.x_m)
        fe = self.cfg.limits.following_error_m
        if jump >= fe:
            raise P.ProtocolError(P.OUT_OF_RANGE, f"{what} {jump * 1e3:.3f} mm from the present position "
                                                  f"exceeds the following-error limit {fe * 1e3:.3f} mm; "
                                                  f"use move, or raise [limits] following_error_m")

    def _need_active(self, cmd: str) -> None:
        P.need_active(cmd, self.state)

    def execute(self, req: P.Request) -> dict[str, Any]:
        """A validated request -> its result map (ProtocolError if refused now). Queries
        answer at once; every other command is logged and published as an event."""
        if req.cmd in self._QUERIES:
            return self._QUERIES[req.cmd](self)
        t_next = (self.loop.k + 1) * self.period_s       # a motion starts on the next tick
        result = self._COMMANDS[req.cmd](self, req.args, t_next)
        self.log.info("command", cmd=req.cmd, id=req.id, **_loggable(req.args))
        self._event("command", cmd=req.cmd, id=req.id, **_public(req.args))
        self._check_state_change()
        return result

    # -- one method per command: (args, t_next) -> result map -------------------------------
    def _ping(self) -> dict[str, Any]:
        return {"time_s": time.time(), "monotonic_s": time.monotonic(), "tick": self.loop.k}

    def _enable(self, a: dict, t_next: float) -> dict[str, Any]:
        st = self.state
        if st == "fault":
            raise P.ProtocolError(P.WRONG_STATE, f"latched fault {self.status()['fault']!r}: reset first")
        if st == "active":
            return {"already": True}
        try:
            self.loop.enable()
        except LifecycleError as exc:
            raise P.ProtocolError(P.WRONG_STATE, str(exc)) from None
        return {}

    def _disable(self, a: dict, t_next: float) -> dict[str, Any]:
        self.loop.disable()
        return {}

    def _estop(self, a: dict, t_next: float) -> dict[str, Any]:
        self.supervisor.estop()
        self.loop.current_a = 0.0            # disabled now: status `i` says so before the next tick
        self.reference.hold(self.loop.x_m)
        return {}

    def _reset(self, a: dict, t_next: float) -> dict[str, Any]:
        if self.state != "fault":
            return {"already": True}
        why = self.supervisor.cause_persists()
        if not self.supervisor.reset():
            why = why or f"the axis reports its cause persists: {self.axis.fault_detail or 'fault'}"
            raise P.ProtocolError(P.WRONG_STATE, f"cannot reset: {why}")
        self.reference.hold(self.loop.x_m)
        note = self.axis.reset_note
        if note:
            self.log.warning("reset_note", detail=note)
            return {"note": note}
        return {}

    def _hold(self, a: dict, t_next: float) -> dict[str, Any]:
        ref = self.reference
        ref.hold(ref.last_m)
        return {"xr": ref.last_m}

    def _stop(self, a: dict, t_next: float) -> dict[str, Any]:
        """Decelerated stop from the reference's present position and velocity."""
        ref = self.reference
        now = ref.now
        acc = stop_deceleration(now.p_m, now.v_m_per_s, self.cfg.commands.stop_a_m_per_s2, ref.segment,
                                self.ranges.soft_travel_m)
        seg = Stop(ref.last_m, now.v_m_per_s, acc, t_next)
        ref.set(seg)
        return {"xr_final": seg.final_m, "duration_s": seg.duration_s, "a": acc}

    def _control(self, a: dict, t_next: float) -> dict[str, Any]:
        return {"enforced": False}                 # control is the front-end's (controller.service.auth)

    def _step(self, a: dict, t_next: float) -> dict[str, Any]:
        self._need_active("step")
        self._check_jump("a step of", a["target"])
        self.reference.set(Step(self.reference.last_m, a["target"], t_next))
        return {"t0": t_next, "k0": self.loop.k + 1}

    def _move(self, a: dict, t_next: float) -> dict[str, Any]:
        self._need_active("move")
        seg = Move(self.reference.last_m, a["target"], a["v_max"], a["a_max"], t_next)
        if seg.duration_s <= 0.0:                 # no profile (a distance below rounding): it would jump
            self._check_jump("a move of zero duration to", a["target"])
        why = self.feasibility.check_move(seg.v, seg.a)
        if why:
            raise P.ProtocolError(P.OUT_OF_RANGE, why)
        self.reference.set(seg)
        return {"duration_s": seg.duration_s, "t0": t_next}

    def _sine(self, a: dict, t_next: float) -> dict[str, Any]:
        self._need_active("sine")
        off = a.get("offset", self.reference.last_m)
        s = self.ranges.soft_travel_m
        if abs(off) + a["amplitude"] > s:
            raise P.ProtocolError(P.OUT_OF_RANGE, f"offset {off!r} m +- amplitude {a['amplitude']!r} m "
                                                  f"leaves the soft travel +-{s} m")
        self._check_jump("the sine starts at its offset,", off)
        why = self.feasibility.check_sine(a["amplitude"], a["frequency"])
        if why:
            raise P.ProtocolError(P.OUT_OF_RANGE, why)
        seg = Sine(off, a["amplitude"], a["frequency"], t_next, a.get("cycles", 0.0))
        self.reference.set(seg)
        if a.get("cycles", 0.0) > 0:
            return {"t0": t_next, "offset": off, "xr_final": seg.final_m, "duration_s": seg.t_end_s - t_next}
        return {"t0": t_next, "offset": off}

    def _trajectory(self, a: dict, t_next: float) -> dict[str, Any]:
        slot = a.get("slot")
        if slot is not None:                       # from the front-end: the tag is seen, whatever follows
            self.slot_tag_seen = a.get("tag", 0)
        self._need_active("trajectory")
        if slot is not None:                       # points and spline in a shared slot, checked there
            slots = self.channel.slots if self.channel is not None else None
            if slots is None:
                raise P.ProtocolError(P.INTERNAL, "this core has no trajectory slots")
            try:
                pts, coeffs = slots.view(slot, a.get("tag"), a.get("n"), a.get("dt"))
            except SlotError as exc:
                raise P.ProtocolError(P.INTERNAL, str(exc)) from None
            self._check_jump("the first trajectory point is", pts[0])
        else:                                      # in-process: the points themselves; the front-end's part here
            pts = a["points"]
            self._check_jump("the first trajectory point is", float(pts[0]))
            coeffs = spline_coefficients(pts)[1:]
            why = self.feasibility.check_spline(coeffs[0], coeffs[1], coeffs[2], a["dt"])
            if why:
                raise P.ProtocolError(P.OUT_OF_RANGE, why)
        seg = Buffered(pts, a["dt"], t_next, coeffs)
        seg.slot = -1 if slot is None else slot
        self.reference.set(seg)
        return {"t0": t_next, "duration_s": seg.n_last * seg.dt_s}

    def _controller(self, a: dict, t_next: float) -> dict[str, Any]:
        loop, name = self.loop, a["name"]
        if name not in self.laws:
            raise P.ProtocolError(P.WRONG_STATE, f"controller {name!r} is not configured on this service "
                                                 f"(have {', '.join(sorted(self.laws))})")
        ff_want = a.get("feedforward", loop.feedforward_on)
        if ff_want and loop.feedforward is None:
            raise P.ProtocolError(P.WRONG_STATE, "no feedforward on this service: the design file has no "
                                                 "[feedforward] table (re-run nctf design)")
        if self.laws[name] is not loop.law or ff_want != loop.feedforward_on:
            if self.state == "active":
                still = self.reference.segment.done(t_next) and abs(loop.xr_m - loop.x_m) <= self.cfg.loop.switch_error_m
                if not still:
                    raise P.ProtocolError(P.WRONG_STATE, "controller switch needs the stage inactive or holding "
                                          f"still (reference at rest, |e| <= {self.cfg.loop.switch_error_m} m)")
            loop.set_law(self.laws[name])
            loop.set_feedforward(loop.feedforward, ff_want)
        return {"controller": name, "feedforward": loop.feedforward_on}

    _QUERIES = {"ping": _ping, "status": lambda self: self.status()}
    _COMMANDS = {"enable": _enable, "disable": _disable, "estop": _estop, "reset": _reset, "hold": _hold,
                 "stop": _stop, "acquire": _control, "release": _control, "step": _step, "move": _move,
                 "sine": _sine, "trajectory": _trajectory, "controller": _controller}

    def _poll_channel(self, now_ns: int) -> None:
        """At most commands_per_tick messages from the front-end (NOBLOCK)."""
        ch = self.channel
        for _ in range(self.cfg.zmq.commands_per_tick):
            frames = ch.recv()
            if frames is None:
                return
            self._frontend_seen_ns = now_ns
            if not self.frontend_connected:
                self.frontend_connected = True
                self.log.info("frontend_connected")
                self._event("frontend_connected")
            if frames[0] != K_REQ or len(frames) != 3:
                continue                                     # a heartbeat (K_HB), or not for us
            try:
                body = P.unpack(frames[2])
                req = P.Request(cmd=body["cmd"], id=body.get("id"), args=body.get("args") or {})
            except Exception as exc:  # noqa: BLE001 - the front-end sent something broken: refuse it, carry on
                reply = P.error_reply(None, P.INTERNAL, f"core could not read a request: {type(exc).__name__}")
            else:
                reply = self.execute_request(req)
            ch.send_reply(frames[1], reply, self.status())

    def _watch_frontend(self, now_ns: int) -> None:
        """The front-end is gone (no message or heartbeat for frontend_timeout_s): the
        core holds the stage (docs/service.md): the loop stays closed, an accepted
        motion runs to its planned end, and a restarted front-end takes over."""
        if self.frontend_connected and now_ns - self._frontend_seen_ns > self.frontend_timeout_ns:
            self.frontend_connected = False
            self.frontend_losses += 1
            self.log.warning("frontend_lost", timeout_s=self.cfg.rt.frontend_timeout_s, state=self.state,
                             x_m=self.loop.x_m, policy="hold")

    # -- the real-time loop ------------------------------------------------------------------
    def request_stop(self, reason: str) -> None:
        self.stop_requested = True
        self.stop_reason = reason

    def _on_signal(self, signum: int, frame: Any) -> None:  # noqa: ARG002
        self.stop_requested = True
        self.stop_reason = signal.Signals(signum).name
        # the stop is under way and bounded: a second TERM/INT (systemd signals the whole
        # group and the launcher forwards one more) must not kill the process in its
        # last steps, where Python's finalisation puts the default action back (exit 143
        # with the drive already safe: a stopped unit reported as failed)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    def install_signal_handlers(self) -> None:
        signal.signal(signal.SIGTERM, self._on_signal)
        signal.signal(signal.SIGINT, self._on_signal)
        signal.signal(signal.SIGHUP, signal.SIG_IGN)     # a reload is the front-end's (its keys), never the loop's

    def run(self, max_ticks: int | None = None, seconds: float | None = None) -> int:
        """Run until stopped (signal, request_stop, max_ticks or seconds). Returns the
        process exit code. The amplifier is disabled with zero current on every path."""
        log = self.log
        try:
            log.info("core_start", config=self.cfg.path, backend=self.cfg.loop.backend,
                     period_s=self.period_s, controller=self.law_name(), batch_ticks=self.batch_ticks,
                     clock=type(self.clock).__name__, pid=os.getpid())
            if self.realtime:
                rt = self.cfg.rt
                self.rt_report = setup_realtime(rt.fifo_priority, rt.cpu, rt.mlockall, rt.gc_freeze, rt.cpu_latency_us)
                for r in self.rt_report:
                    (log.info if r["applied"] else log.warning)("rt_setup", **r)
            if seconds is not None and seconds > 0:
                n = int(math.ceil(seconds / self.period_s))
                max_ticks = n if max_ticks is None else min(max_ticks, n)
            log.info("core_running")
            self._check_state_change()
            self.in_loop = True
            self._loop(max_ticks)
        except BaseException as exc:  # noqa: BLE001 - the safe state first, then report
            self.supervisor.internal()
            self.exit_code = EXIT_TICK_EXCEPTION
            self.stop_reason = f"exception: {type(exc).__name__}: {exc}"
            log.error("tick_exception", error=repr(exc), traceback=traceback.format_exc(), tick=self.loop.k)
        finally:
            self.in_loop = False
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
        ch = self.channel
        readable = ch.readable if ch is not None else None
        # status to the front-end: what it answers `status` with and judges state by
        sta_every = max(1, int(round(1.0 / (self.cfg.rt.core_status_hz * period_s))))
        summary_every = max(1, int(round(self.cfg.rt.overrun_summary_s / period_s)))
        stall_ns = int(self.cfg.rt.max_stall_s * 1e9)
        max_catch_up = self.max_stall_ticks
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
        loop = self.loop
        ref = self.reference
        note_cause = self._note_cause
        t_tick_end = t_idle = now_ns()
        prev_read = prev_tick = 0
        half_T = T // 2
        max_defer = MAX_DEFER_PERIODS
        deferred = 0
        next_sta = n_run + sta_every
        next_summary = n_run + summary_every
        while not self.stop_requested and n_run != limit:
            deadline = t0 + k * T
            t_idle = now_ns()                 # the previous period's work ends here
            now = wait(deadline)
            # -- critical section: overrun policy, the tick ---------------------------
            skipped = 0
            stalled = False
            if now - deadline >= T:           # its whole period has passed: skip, do not burst
                if now - deadline > self.wake_late_max_ns:
                    self.wake_late_max_ns = now - deadline
                if now - deadline > stall_ns:  # a stall, not an overrun: fault in this tick
                    stalled = self._stall(now - deadline)
                k, skipped = schedule(k, now, t0, T)
                note_cause(now, deadline, t_idle, prev_read, prev_tick, t_idle - t_tick_end, skipped)
                deadline = t0 + k * T
                sup.note_overrun(k * period_s)
            late_s = (now - deadline) * 1e-9
            tick(k, late_s, 0.0, skipped if skipped <= max_catch_up else 0)
            t_tick_end = now_ns()
            prev_read = loop.read_ns
            prev_tick = t_tick_end - now
            c_s = prev_tick * 1e-9
            j = (rec.count - 1) % cap
            if stalled and self.axis.lost_code != FAULT_NONE:
                self._stall_was_lost_transport(flags_arr, j)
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
            # the rest can wait a period: not in one that has less than half of it left
            # (a tick run late, after a skip), where it would make the next one late too
            # and start a cascade of skips; at most max_defer periods in a row
            if t_tick_end - deadline > half_T and deferred < max_defer:
                deferred += 1
                self.deferred_periods += 1
                continue
            deferred = 0
            if rec.count - self.batch_start >= B:
                self._close_batch(B)
            if ref.retired is not None:          # a trajectory replaced last period: free it now
                ref.release_retired()
            if readable is not None:
                if readable():
                    self._poll_channel(now)
                if n_run >= next_sta:
                    next_sta = n_run + sta_every
                    ch.send_status(self.status())
                    self._watch_frontend(now)
            if n_run >= next_summary:
                next_summary = n_run + summary_every
                if self._summary_overruns:
                    self._overrun_summary()

    def _note_cause(self, now: int, deadline: int, t_idle: int, read_ns: int, tick_ns: int, after_ns: int,
                    skipped: int) -> None:
        """Say what an overrun (a wake-up at `now`, a period or more after `deadline`)
        came from: the larger of the two parts of the lateness decides. "wake": the
        previous period's work was done by `t_idle`, the thread ran again only later
        (the sleep overshot, or the CPU was taken: another thread, the hypervisor).
        Otherwise the previous period's work itself ran into this one, by its longest
        part: "read" (axis.read(), the device exchange: waiting on a late frame or
        being descheduled inside it), "tick" (the law, supervisor, write, recorder) or
        "after" (telemetry, status, commands from the front-end)."""
        work = t_idle - deadline
        wake = now - (t_idle if work > 0 else deadline)
        if wake >= work:
            cause, part = "wake", wake
        else:
            rest = tick_ns - read_ns
            if read_ns >= rest and read_ns >= after_ns:
                cause, part = "read", read_ns
            elif rest >= after_ns:
                cause, part = "tick", rest
            else:
                cause, part = "after", after_ns
        c = self.overrun_causes[cause]
        c[0] += 1
        c[1] += skipped
        if part > c[2]:
            c[2] = part

    def _stall(self, late_ns: int) -> bool:
        """One wake-up later than max_stall_s: the drive has held a stale current that
        long. While active that is a fault before this tick runs (zero current now).
        True if it tripped."""
        self.stalls += 1
        if self.axis.state == ACTIVE and self.supervisor.fault_code == FAULT_NONE:
            self.supervisor.trip(FAULT_STALL, f"loop stalled {late_ns * 1e-6:.1f} ms "
                                              f"(> max_stall_s {self.cfg.rt.max_stall_s * 1e3:g} ms)")
            return True
        return False

    def _stall_was_lost_transport(self, flags_arr: Any, j: int) -> None:
        """The tick right after the stall found a device's transport gone (EOF, reset,
        closed port): the loop stalled because the device went away (e.g. a write to a
        pty whose other end is being closed waits in the kernel for the hang-up), so the
        fault is that device's (sensor / actuator), with the stall in its detail."""
        sup = self.supervisor
        stall_detail = sup.fault_detail
        if sup.reclassify_stall(self.axis.lost_code, f"{self.axis.lost_detail} ({stall_detail})"):
            flags_arr[j] = (int(flags_arr[j]) & ~FLAG_CODE_MASK) | (sup.fault_code << FLAG_CODE_SHIFT)   # this tick's record too
            self.log.warning("stall_was_lost_transport", fault=FAULT_NAMES.get(sup.fault_code, "?"),
                             detail=sup.fault_detail)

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
        if self.channel is not None:
            k0 = int(rec.arrays["k"][start])
            # seq = the batch's index: a batch the channel drops is a gap every client sees
            self.channel.send_tlm(P.encode_tlm(self.batches_local - 1, k0, n, self.period_s, rec.arrays, start))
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
            if self.channel is not None:
                self.channel.send_status(st)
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
        if self.channel is not None:
            self.channel.close()


def _public(args: dict[str, Any]) -> dict[str, Any]:
    """A command's arguments as its `command` event shows them (docs/protocol.md): as
    the client sent them, lists as `<name>_n`; a trajectory's points reach the core in a
    slot (slot, tag, n: the front-end's and core's business), so `points_n` = n."""
    if "slot" in args and "tag" in args:
        return {**{k: v for k, v in args.items() if k not in ("slot", "tag", "n")}, "points_n": args.get("n")}
    return _loggable(args)


def _loggable(args: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in args.items():
        if not isinstance(v, str) and hasattr(v, "__len__"):          # points, spline: their size
            out[f"{k}_n"] = len(v)
        else:
            out[k] = v
    return out


class CoreLogWriter:
    """structlog's logger for the core process: while the loop runs, each line goes, packed
    (logs.CORE_PROCESSORS), to the front-end through the channel, which renders and writes
    it (NOBLOCK; a full channel drops the line and counts it), so a stalled stderr or log
    file never stalls the tick. Before and after the loop, and when no front-end takes
    the line then, it is rendered here and written to `stream`."""

    def __init__(self, channel: CoreChannel, stream: Any) -> None:
        self.channel = channel
        self.stream = stream
        self.service: Service | None = None

    def msg(self, message: bytes) -> None:
        """`message`: one line packed by logs.CORE_PROCESSORS (the front-end renders it)."""
        if self.channel.send_log(message):
            return
        svc = self.service
        if svc is None or not svc.in_loop:
            self.stream.write(logs.render_packed(message) + "\n")
            self.stream.flush()

    log = debug = info = warn = warning = error = critical = exception = fatal = msg


def core_logger(ch: CoreChannel, stream: Any, level: str) -> tuple[CoreLogWriter, Any]:
    """The core process's logger: lines packed into the channel (CoreLogWriter)."""
    import structlog
    writer = CoreLogWriter(ch, stream)
    log = structlog.wrap_logger(writer, processors=logs.CORE_PROCESSORS,
                                wrapper_class=structlog.make_filtering_bound_logger(logs.LEVELS[level]))
    return writer, log.bind(process="core")


def wait_for_frontend(ch: CoreChannel, timeout_s: float, stopped: Any = lambda: False) -> bool:
    """Before the loop starts: wait until the front-end is connected (its heartbeat),
    or a stop is asked for."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not stopped():
        if ch.pull.poll(100):
            if ch.recv() is not None:
                return True
    return False


def _io_cpus(core_cpu: int, realtime: bool) -> list[int]:
    """The CPUs for the channel's zmq I/O thread: all this process may use but the
    loop's ([rt] cpu), when the loop is pinned and another CPU is left; else any."""
    if not realtime or core_cpu < 0 or not hasattr(os, "sched_getaffinity"):
        return []
    return sorted(os.sched_getaffinity(0) - {core_cpu})


def _fixed_mmap_threshold(threshold_bytes: int = 128 * 1024) -> None:
    """glibc raises its mmap threshold after a large block is freed, so the next
    trajectories' arrays come from the heap and are never returned; with mlockall the
    core's RSS then only grows. A fixed threshold keeps large blocks mmapped, freed
    back to the system when a trajectory is replaced (mallopt M_MMAP_THRESHOLD = -3)."""
    try:
        import ctypes
        ctypes.CDLL(None).mallopt(-3, threshold_bytes)
    except (OSError, AttributeError):
        pass


class StartupInterrupted(BaseException):
    """SIGTERM/SIGINT while the core starts (BaseException: no `except Exception` on the
    way swallows it)."""


def core_main(argv: list[str] | None = None) -> int:
    """The core process (`nctf serve` starts it): the loop and its channel."""
    import argparse
    import sys

    from controller import deploy_config
    ap = argparse.ArgumentParser(prog="nctf-core")
    ap.add_argument("--config", required=True)
    ap.add_argument("--runtime-dir", required=True)
    ap.add_argument("--seconds", type=float, default=0.0)
    ap.add_argument("--log-file", default=None)
    ap.add_argument("--no-rt", action="store_true")
    ap.add_argument("--frontend-wait-s", type=float, default=60.0)
    args = ap.parse_args(argv)
    from controller.service.channel import die_with_parent
    die_with_parent()
    if os.getppid() == 1:                              # the launcher is already gone
        return 1
    cfg = deploy_config.load(args.config)
    _fixed_mmap_threshold()
    stream = logs.configure(cfg.log.level, args.log_file if args.log_file is not None else cfg.log.file)
    ch = CoreChannel(args.runtime_dir, in_hwm=cfg.zmq.pending_max + ESTOP_RESERVE, io_cpus=_io_cpus(cfg.rt.cpu, not args.no_rt),
                     trajectory_points_max=cfg.commands.trajectory_points_max)
    writer, log = core_logger(ch, stream, cfg.log.level)

    stops: list[int] = []

    def interrupt(signum: int, frame: Any) -> None:  # noqa: ARG001
        # once: a Ctrl-C reaches this process and the launcher then sends SIGTERM too;
        # a second raise landed in the first one's clean-up (a traceback, exit 1)
        stops.append(signum)
        if len(stops) == 1:
            raise StartupInterrupted(signal.Signals(signum).name)

    # a stop while the devices start up (an SDO start-up can wait seconds for a booting
    # drive): abort it, the drive left disabled by start_up's own clean-up
    signal.signal(signal.SIGTERM, interrupt)
    signal.signal(signal.SIGINT, interrupt)
    try:
        svc = Service(cfg, realtime=not args.no_rt, channel=ch, log=log)
    except StartupInterrupted as exc:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        log.warning("startup_interrupted", signal=str(exc))
        ch.close(0)
        return 0                                        # a stop by signal is exit 0 (docs/service.md)
    except Exception as exc:  # noqa: BLE001 - start-up failure: say why, exit non-zero
        log.error("startup_failed", error=str(exc), kind=type(exc).__name__)
        print(f"nctf serve: start-up failed: {exc}", file=sys.stderr)
        ch.close(0)
        return 2
    writer.service = svc
    svc.install_signal_handlers()
    print("ready", flush=True)                          # the launcher starts the front-end now
    if not wait_for_frontend(ch, args.frontend_wait_s, lambda: svc.stop_requested):
        if svc.stop_requested:                           # the launcher's stop (the front-end failed, or a signal)
            log.warning("stopped_during_startup", reason=svc.stop_reason, detail="stopped while waiting for the "
                        "front-end (if it failed, its own line says why)")
        else:
            log.error("startup_failed", error=f"no front-end within {args.frontend_wait_s} s")
        svc._shutdown()
        return 0 if svc.stop_requested else 2              # a stop by signal is exit 0 (docs/service.md)
    svc.frontend_connected = True
    svc._frontend_seen_ns = svc.clock.now_ns()
    return svc.run(seconds=args.seconds if args.seconds > 0 else None)


if __name__ == "__main__":
    raise SystemExit(core_main())
