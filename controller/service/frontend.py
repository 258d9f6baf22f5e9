"""The front-end process of the controller service (docs/service.md, "Two
processes"): every socket that faces clients, all decoding and validation, rate
limits, subscriptions, status and logging. It talks to the real-time core only
through controller.service.channel, so nothing a client does reaches the loop except an
already validated, compact request, at most `commands_per_tick` per period.

    ROUTER (commands)  <- clients       XPUB (telemetry) -> subscribers
          |  decode, validate, rate-limit, answer ping/status from the cached status
          v
    PUSH core-in  ---->  core  ---->  PULL core-out (replies, tlm, evt, sta, log lines)

A subscriber that does not read loses its own messages (the XPUB drops per
subscriber at its high-water mark; seq numbers show the gap), never anyone else's.
Subscriptions are applied by hand (XPUB_MANUAL) and only for prefixes of the three
topics, so a flood of distinct subscriptions costs nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import os
import signal
import sys
import time
from typing import Any

import zmq

from controller.loop.trajectory import spline_coefficients
from controller.service.build import build_feedforward, ranges_of
from controller.service import auth as A
from controller.service import channel as C
from controller.service.channel import ESTOP_RESERVE
from controller.service import logs
from controller.service import protocol as P
from controller.service.slots import SlotBook, SlotError
from hal.errors import NctfError

EXIT_CORE_LOST = 3
TOPICS = (P.TOPIC_TLM, P.TOPIC_EVT, P.TOPIC_STA)
CLIENT_IDLE_S = 10.0
PENDING_TIMEOUT_S = 5.0
AUDIT_SUMMARY_S = 10.0
INTERNAL_ENV: list[bytes] = []          # a request of the front-end's own (the safe stop): no client to answer


class TokenBucket:
    __slots__ = ("rate", "burst", "tokens", "t_s")

    def __init__(self, rate_hz: float, burst: int, now_s: float) -> None:
        self.rate, self.burst, self.tokens, self.t_s = rate_hz, float(burst), float(burst), now_s

    def take(self, now_s: float) -> bool:
        self.tokens = min(self.burst, self.tokens + (now_s - self.t_s) * self.rate)
        self.t_s = now_s
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class FrontEnd:
    def __init__(self, cfg: Any, runtime_dir: str, log: Any, log_stream: Any = None) -> None:
        self.cfg = cfg
        _, self.feasibility = build_feedforward(cfg, log)
        self.z = cfg.zmq
        self.log = log
        self.log_stream = log_stream
        self.ranges = ranges_of(cfg)
        self.ctx = zmq.Context(io_threads=1)
        au = cfg.auth
        self.auth = A.Auth(au.server_key, au.clients, au.local_role)
        self.auth.start(self.ctx)
        self.control = A.Control(au.lease_s)
        self.enforce_control = self.auth.keyed       # without keys every client is `local`: no one to share with
        self.command_endpoint, self.telemetry_endpoint = self.z.command, self.z.telemetry
        self._bind_client_sockets()
        self.core = C.FrontChannel(runtime_dir, self.ctx, in_hwm=self.z.pending_max + ESTOP_RESERVE)
        self.status: dict[str, Any] = {"state": "inactive"}
        self.core_seen_s = 0.0
        self.core_ever_seen = False
        self.pending: dict[bytes, tuple] = {}     # fid -> (envelope, sent at, cmd, id, (principal, address))
        self.slot_book = SlotBook()              # which trajectory slot is free to write
        self._fids = itertools.count(1)
        self.clients: dict[bytes, TokenBucket] = {}
        self.subscriptions = 0
        self.seq = {P.TOPIC_EVT: 0, P.TOPIC_STA: 0}
        self.counters = {"requests": 0, "busy": 0, "refused": 0, "forwarded": 0, "subscriptions_ignored": 0,
                         "tlm_forwarded": 0, "core_logs": 0, "forbidden": 0, "locked": 0}
        self.audit_counts: dict[str, dict[str, int]] = {}
        self.reload_requested = False
        self.rebinds = 0
        self.stop_requested = False
        self.stop_reason = ""
        self.exit_code = 0

    def _bind_client_sockets(self) -> None:
        """The ROUTER and the XPUB, CURVE servers when the service has keys. Called again
        after a reload that revoked a key: every client then connects (and is
        authenticated) again, and a revoked one cannot."""
        z = self.z
        cmd = self.ctx.socket(zmq.ROUTER)
        cmd.setsockopt(zmq.LINGER, 0)
        cmd.setsockopt(zmq.SNDHWM, 1000)
        cmd.setsockopt(zmq.RCVHWM, 1000)
        cmd.setsockopt(zmq.MAXMSGSIZE, 4 * z.max_request_bytes)   # beyond this the peer is dropped
        self.auth.secure(cmd)
        pub = self.ctx.socket(zmq.XPUB)
        pub.setsockopt(zmq.SNDHWM, z.telemetry_hwm)      # per subscriber; beyond it only that one loses
        pub.setsockopt(zmq.SNDBUF, 256 * 1024)           # kernel buffer per subscriber: bounded, so a
                                                         # stalled one starts losing in ~3 s, not ~30 s
        pub.setsockopt(zmq.XPUB_MANUAL, 1)
        pub.setsockopt(zmq.LINGER, 500)
        pub.setsockopt(zmq.MAXMSGSIZE, 1024)             # a subscription is short
        self.auth.secure(pub)
        _bind(cmd, self.command_endpoint)
        _bind(pub, self.telemetry_endpoint)
        self.cmd, self.pub = cmd, pub
        self.command_endpoint = cmd.getsockopt_string(zmq.LAST_ENDPOINT)     # "*" resolved: a rebind keeps the port
        self.telemetry_endpoint = pub.getsockopt_string(zmq.LAST_ENDPOINT)
        self.subscriptions = 0

    def reload_keys(self, now_s: float) -> bool:
        """SIGHUP: read the server key and the allow-list again. A removed, revoked or
        changed key loses its connections (both sockets are bound anew) and, if it held
        control, control (with the safe stop). A broken file keeps the old keys."""
        try:
            added, gone = self.auth.reload()
        except Exception as exc:  # noqa: BLE001 - ConfigError or an OSError: say it, keep the old keys
            self.log.error("keys_reload_failed", error=str(exc), kept="the previous keys")
            return False
        self.log.info("keys_reloaded", clients=len(self.auth.by_name), added=sorted(added), removed=sorted(gone))
        if gone:
            for name in gone:
                h = self.control.drop(name)
                if h is not None:
                    self._lost_control(h, "key revoked", now_s)
            self.cmd.close(0)
            self.pub.close(0)
            self._bind_client_sockets()
            self.rebinds += 1
        return True

    # -- client requests ------------------------------------------------------------------------
    def _reply(self, env: list[bytes], reply: dict[str, Any]) -> None:
        try:
            self.cmd.send_multipart(env + [P.pack(reply)], zmq.NOBLOCK)
        except zmq.ZMQError:
            pass                                        # the client is gone or stalled

    def _client_ok(self, ident: bytes, now_s: float) -> str:
        """'' or why this client is refused with busy."""
        b = self.clients.get(ident)
        if b is None:
            if len(self.clients) >= self.z.max_clients:
                for k in [k for k, v in self.clients.items() if now_s - v.t_s > CLIENT_IDLE_S]:
                    del self.clients[k]
                if len(self.clients) >= self.z.max_clients:
                    return f"{len(self.clients)} clients connected, at most [zmq] max_clients = {self.z.max_clients}"
            b = self.clients[ident] = TokenBucket(self.z.client_rate_hz, self.z.client_burst, now_s)
        if not b.take(now_s):
            return f"more than {self.z.client_rate_hz:g} requests/s (burst {self.z.client_burst}) from this client"
        return ""

    def handle_batch(self, batch: list[list[Any]], now_s: float) -> None:
        """The requests one poll found. An estop is served before whatever came in with
        it (a trajectory's spline can take tens of ms); the rest keep their order."""
        batch.sort(key=_not_estop)                      # stable
        for frames in batch:
            self.handle(frames, now_s)

    def handle(self, frames: list[Any], now_s: float) -> None:
        """One request from the ROUTER (frames received with copy=False: the last one
        carries the ZAP User-Id and the peer address)."""
        self.counters["requests"] += 1
        last = frames[-1]
        data = [f.bytes if isinstance(f, zmq.Frame) else f for f in frames]
        if len(data) == 3 and data[1] == b"":            # REQ client: [id, "", payload]
            env, raw = data[:2], data[2]
        elif len(data) == 2:                            # DEALER client: [id, payload]
            env, raw = data[:1], data[1]
        else:                                           # REQ ([id, "", ...]) or DEALER with more frames
            env = data[:2] if len(data) > 2 and data[1] == b"" else data[:1]
            self._reply(env, P.error_reply(None, P.BAD_REQUEST, "a request is one msgpack frame"))
            return
        who = self.auth.principal(last)
        if who is None:                                 # its key was revoked since it connected
            self.counters["forbidden"] += 1
            self._audit(None, A.Auth.address(last), "?", None, P.FORBIDDEN, "key not on the allow-list")
            self._reply(env, P.error_reply(P.peek_id(raw), P.FORBIDDEN, "this key is not (or no longer) on the allow-list"))
            return
        estop = P.is_estop(raw)                         # past every load limit below (ESTOP_RESERVE)
        why = "" if estop else self._client_ok(env[0], now_s)
        if why:
            self.counters["busy"] += 1
            self._count(who, "busy")
            self._reply(env, P.error_reply(P.peek_id(raw), P.BUSY, why))
            return
        self.control.touch(who, now_s)                  # any request of the holder renews its lease
        rid = None
        try:
            rid, req = P.validate_raw(raw, self.z.max_request_bytes, self.ranges, self.status.get("state", "?"),
                                      gate=lambda c: self._gate(who, c))
        except P.ProtocolError as exc:
            rid = getattr(exc, "rid", None)
            self.counters["locked" if exc.code == P.LOCKED else "forbidden" if exc.code == P.FORBIDDEN
                          else "refused"] += 1
            self._audit(who, A.Auth.address(last), getattr(exc, "cmd", "?"), rid, exc.code, exc.message)
            self._reply(env, P.error_reply(rid, exc.code, exc.message))
            return
        except Exception as exc:  # noqa: BLE001 - a bug in validation: report it, keep serving
            self.log.error("validation_internal_error", error=repr(exc))
            self._reply(env, P.error_reply(rid, P.INTERNAL, f"{type(exc).__name__}: {exc}"))
            return
        cmd = req.cmd
        address = A.Auth.address(last)
        if not self.core_ever_seen:                     # no status from the core yet: nothing true to say
            self.counters["busy"] += 1
            self._reply(env, P.error_reply(rid, P.BUSY, "the real-time core is not running yet"))
            return
        if cmd in A.QUERIES or cmd in A.CONTROL:
            if cmd in A.QUERIES:
                self._count(who, "queries")
            self._reply(env, self._answer_here(who, address, req, now_s))
            return
        if len(self.pending) >= self.z.pending_max + (ESTOP_RESERVE if estop else 0):
            self.counters["busy"] += 1
            self._count(who, "busy")
            self._reply(env, P.error_reply(rid, P.BUSY, f"{len(self.pending)} requests wait for the core, "
                                                        f"at most [zmq] pending_max = {self.z.pending_max}"))
            return
        args = dict(req.args)
        slot = None
        if cmd == "trajectory":
            slot = self.slot_book.free_slot(now_s)
            if slot is None:
                self.counters["busy"] += 1
                self._count(who, "busy")
                self._reply(env, P.error_reply(rid, P.BUSY, "a trajectory upload is still with the core"))
                return
            # the costly part of a trajectory is done here, not in the core: the spline
            # (controller.loop.trajectory) and the check that the amplifier can follow it
            pts = args.pop("points")
            coeffs = spline_coefficients(pts)[1:]         # c1, c2, c3 (c0 is the points)
            why = self.feasibility.check_spline(coeffs[0], coeffs[1], coeffs[2], args["dt"])
            if why:
                self.counters["refused"] += 1
                self._audit(who, address, cmd, rid, P.OUT_OF_RANGE, why)
                self._reply(env, P.error_reply(rid, P.OUT_OF_RANGE, why))
                return
            try:                                          # into the shared slot the core does not play
                tag = self.core.slots().write(slot, pts, coeffs, args["dt"])
            except (OSError, SlotError) as exc:
                self.log.error("trajectory_slots_unavailable", error=str(exc))
                self._reply(env, P.error_reply(rid, P.INTERNAL, f"no trajectory slots from the core: {exc}"))
                return
            args.update(slot=slot, tag=tag, n=len(pts))
        if not self._forward(env, P.Request(cmd=cmd, id=req.id, args=args), now_s, (who, address)):
            self.counters["busy"] += 1
            self._count(who, "busy")
            self._reply(env, P.error_reply(rid, P.BUSY, "the core's request queue is full"))
        elif slot is not None:
            self.slot_book.sent(slot, args["tag"], now_s)

    def _forward(self, env: list[bytes], req: P.Request, now_s: float,
                 who: tuple[A.Principal | None, str]) -> bool:
        fid = next(self._fids).to_bytes(8, "little")
        body = {"cmd": req.cmd, "id": req.id, "args": req.args}
        if not self.core.send_request(fid, body):
            return False
        self.counters["forwarded"] += 1
        self.pending[fid] = (env, now_s, req.cmd, req.id, who)
        return True

    def _gate(self, who: A.Principal, cmd: str) -> None:
        """Role, then control: forbidden or locked (before the arguments are looked at)."""
        if not self.auth.allowed(who, cmd):
            raise P.ProtocolError(P.FORBIDDEN, f"{cmd!r} needs the role operator; {who.name!r} is {who.role}")
        if self.enforce_control and cmd not in A.NEEDS_CONTROL_EXCEPT and not self.control.holds(who):
            h = self.control.holder
            raise P.ProtocolError(P.LOCKED, f"{cmd!r} needs control: send acquire first" if h is None else
                                  f"{cmd!r} needs control, and control is held by {h.name!r}")

    def _answer_here(self, who: A.Principal, address: str, req: P.Request, now_s: float) -> dict[str, Any]:
        """ping, status, acquire, release: the front-end's own."""
        rid, cmd = req.id, req.cmd
        if cmd == "ping":
            return P.ok_reply(rid, {"time_s": time.time(), "monotonic_s": time.monotonic(),
                                    "tick": self.status.get("tick", -1)})
        if cmd == "status":
            return P.ok_reply(rid, self.status_reply(who, now_s))
        if cmd == "acquire":
            fresh = not self.control.holds(who)
            why = self.control.acquire(who, address, now_s)
            if why:
                self.counters["locked"] += 1
                self._audit(who, address, cmd, rid, P.LOCKED, why)
                return P.error_reply(rid, P.LOCKED, why)
            self._audit(who, address, cmd, rid, "ok", "")
            if fresh:
                self.publish_event({"kind": "control", "event": "acquired", "holder": who.name, "t": now_s})
            return P.ok_reply(rid, {"holder": who.name, "lease_s": self.control.lease_s,
                                    "enforced": self.enforce_control})
        released = self.control.release(who)             # release
        self._audit(who, address, cmd, rid, "ok", "" if released else "did not hold control")
        if released:
            self.publish_event({"kind": "control", "event": "released", "holder": who.name, "t": now_s})
        return P.ok_reply(rid, {"released": released, "enforced": self.enforce_control})

    def _lost_control(self, holder: A.Principal, reason: str, now_s: float) -> None:
        """The holder's lease lapsed (or its key was revoked): a decelerated stop of any
        motion (docs/protocol.md, "Roles and control")."""
        moving = self.status.get("state") == "active"
        self.log.warning("control_lost", client=holder.name, reason=reason, address=self.control.address,
                         stop=moving)
        self.publish_event({"kind": "control", "event": "lost", "holder": holder.name, "reason": reason,
                            "t": now_s})
        if moving and not self._forward(INTERNAL_ENV, P.Request(cmd="stop", id=f"lease:{holder.name}"), now_s,
                                        (holder, "front-end")):
            self.log.error("safe_stop_not_sent", detail="the core's request queue is full")

    # -- audit ------------------------------------------------------------------------------------
    def _audit(self, who: A.Principal | None, address: str, cmd: str, rid: Any, outcome: str, detail: str) -> None:
        """One line per command (not per query or busy refusal: those are counted, _audit_summary)."""
        self.log.info("audit", client=who.name if who else "?", role=who.role if who else "?", address=address,
                      cmd=cmd, id=rid, outcome=outcome, **({"detail": detail} if detail else {}))

    def _count(self, who: A.Principal, what: str) -> None:
        c = self.audit_counts.setdefault(who.name, {"queries": 0, "busy": 0})
        c[what] += 1

    def _audit_summary(self) -> None:
        if self.audit_counts:
            self.log.info("audit_summary", interval_s=AUDIT_SUMMARY_S, clients=self.audit_counts)
            self.audit_counts = {}

    def status_reply(self, who: A.Principal | None = None, now_s: float | None = None) -> dict[str, Any]:
        out = dict(self.status)
        out.pop("slots", None)                        # the core's word to the front-end (SlotBook)
        out["frontend"] = {**self.counters, "pending": len(self.pending), "clients": len(self.clients),
                           "subscriptions": self.subscriptions}
        out["control"] = self.control.describe(who, time.monotonic() if now_s is None else now_s)
        out["control"]["enforced"] = self.enforce_control
        if who is not None:
            out["client"] = {"name": who.name, "role": who.role}
        return out

    # -- from the core ----------------------------------------------------------------------------
    def _publish(self, topic: bytes, payload: bytes) -> None:
        try:
            self.pub.send_multipart((topic, payload), zmq.NOBLOCK)
        except zmq.ZMQError:
            pass                      # XPUB without NODROP drops per subscriber; EAGAIN does not happen

    def publish_event(self, msg: dict[str, Any]) -> None:
        s = self.seq[P.TOPIC_EVT]
        self.seq[P.TOPIC_EVT] = s + 1
        self._publish(P.TOPIC_EVT, P.pack({"v": P.VERSION, "seq": s, **msg}))

    def publish_status(self) -> None:
        s = self.seq[P.TOPIC_STA]
        self.seq[P.TOPIC_STA] = s + 1
        self._publish(P.TOPIC_STA, P.pack({"v": P.VERSION, "seq": s, **self.status_reply()}))

    def from_core(self, frames: list[bytes], now_s: float) -> None:
        self.core_seen_s = now_s
        kind = frames[0]
        if kind == C.K_TLM:
            self.counters["tlm_forwarded"] += 1
            self._publish(P.TOPIC_TLM, frames[1])
        elif kind == C.K_REP:
            self.status = P.unpack(frames[3])
            self.slot_book.from_status(self.status)
            self.core_ever_seen = True
            p = self.pending.pop(frames[1], None)
            if p is not None:
                env, _, cmd, rid, (who, address) = p
                reply = P.unpack(frames[2])
                err = reply.get("error") or {}
                self._audit(who, address, cmd, rid, "ok" if reply.get("ok") else err.get("code", "?"),
                            err.get("message", ""))
                if env is not INTERNAL_ENV:
                    self._reply(env, reply)
        elif kind == C.K_STA:
            self.status = P.unpack(frames[1])
            self.slot_book.from_status(self.status)
            self.core_ever_seen = True         # ready: a full status is here
        elif kind == C.K_EVT:
            self.publish_event(P.unpack(frames[1]))
        elif kind == C.K_LOG:
            self.counters["core_logs"] += 1
            if self.log_stream is not None:
                self.log_stream.write(logs.render_packed(frames[1]) + "\n")
                self.log_stream.flush()

    # -- subscriptions ------------------------------------------------------------------------------
    def subscription(self, msg: bytes) -> None:
        """XPUB_MANUAL: apply a (un)subscription only for a prefix of a known topic."""
        if not msg or msg[0] not in (0, 1):
            return
        topic = msg[1:]
        if not any(t.startswith(topic) for t in TOPICS):
            self.counters["subscriptions_ignored"] += 1
            return
        if msg[0] == 1:
            if self.subscriptions >= self.z.max_subscriptions:
                self.counters["subscriptions_ignored"] += 1
                return
            self.pub.setsockopt(zmq.SUBSCRIBE, topic)
            self.subscriptions += 1
        else:
            self.pub.setsockopt(zmq.UNSUBSCRIBE, topic)
            self.subscriptions = max(0, self.subscriptions - 1)

    # -- the loop -----------------------------------------------------------------------------------
    def run(self, core_timeout_s: float = 2.0) -> int:
        sta_every_s = 1.0 / self.z.status_hz
        next_sta = next_hb = time.monotonic()
        next_audit = next_sta + AUDIT_SUMMARY_S
        listening = False
        core_lost = False
        poller, bound = None, -1
        while not self.stop_requested:
            if bound != self.rebinds:                    # (re)bound client sockets: poll the new ones
                poller, bound = zmq.Poller(), self.rebinds
                for sock in (self.cmd, self.pub, self.core.pull):
                    poller.register(sock, zmq.POLLIN)
            events = dict(poller.poll(10))
            now = time.monotonic()
            if self.core.pull in events:
                for _ in range(1000):
                    try:
                        frames = self.core.pull.recv_multipart(zmq.NOBLOCK)
                    except zmq.Again:
                        break
                    self.from_core(frames, now)
            if self.cmd in events:
                batch = []
                for _ in range(100):
                    try:
                        batch.append(self.cmd.recv_multipart(zmq.NOBLOCK, copy=False))
                    except zmq.Again:
                        break
                self.handle_batch(batch, now)
            if self.pub in events:
                for _ in range(1000):
                    try:
                        self.subscription(self.pub.recv(zmq.NOBLOCK))
                    except zmq.Again:
                        break
            if not listening and self.core_ever_seen:
                listening = True          # ready: the core runs and its status is here
                self.log.info("listening", command=self.command_endpoint, telemetry=self.telemetry_endpoint,
                              pid=os.getpid(), curve=self.auth.keyed, clients=len(self.auth.by_name),
                              local_role=None if self.auth.keyed else self.auth.local.role)
            lapsed = self.control.expired(now)
            if lapsed is not None:
                self._lost_control(lapsed, f"no request for {self.control.lease_s} s (lease)", now)
            if self.reload_requested:
                self.reload_requested = False
                self.reload_keys(now)
            if now >= next_hb:
                self.core.heartbeat()
                next_hb = now + 0.1
                for fid in [f for f, p in self.pending.items() if now - p[1] > PENDING_TIMEOUT_S]:
                    env, _, _, rid, _ = self.pending.pop(fid)
                    if env is not INTERNAL_ENV:
                        self._reply(env, P.error_reply(rid, P.BUSY, f"the core did not answer within {PENDING_TIMEOUT_S} s"))
            if now >= next_sta:
                next_sta = now + sta_every_s
                if self.core_ever_seen:
                    self.publish_status()
            if now >= next_audit:
                next_audit = now + AUDIT_SUMMARY_S
                self._audit_summary()
            if self.core_ever_seen and now - self.core_seen_s > core_timeout_s:
                core_lost = True
                break
        self._audit_summary()
        if core_lost:
            self.log.error("core_lost", detail=f"no message from the real-time core for {core_timeout_s} s")
            self.publish_event({"kind": "core_lost", "t": now})
            self.exit_code = EXIT_CORE_LOST
        else:
            self.drain_core(0.5)
        self.close()
        return self.exit_code

    def drain_core(self, seconds: float) -> None:
        """After a stop: what the core still sent (its final log lines), for a while."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if not self.core.pull.poll(50):
                continue
            try:
                self.from_core(self.core.pull.recv_multipart(zmq.NOBLOCK), time.monotonic())
            except zmq.Again:
                pass

    def close(self) -> None:
        self.core.close()
        self.cmd.close(0)
        self.pub.close()
        self.auth.stop()
        self.ctx.term()


def _not_estop(frames: list[Any]) -> bool:
    """Sort key: False for an estop request (its payload is the last frame)."""
    last = frames[-1]
    if len(last) > P.PEEK_ID_MAX_BYTES:                 # a trajectory's points: not an estop, not copied
        return True
    return not P.is_estop(last.bytes if isinstance(last, zmq.Frame) else last)


def warm_up() -> None:
    """Run once, before serving, what a first request would otherwise pay for while
    every client waits: the trajectory spline's first call (numpy's import, the
    block recursion's matrix; until 2026-12-18 scipy.interpolate's import, 1.2 s on
    this VM when quiet, 3.5 s under the CI's load, 28 s seen by a review). A warm
    100k-point spline then takes ~4-8 ms (it was ~28-40 ms with scipy's CubicSpline)."""
    import numpy as np
    spline_coefficients(np.zeros(200))          # the long-system path (trajectory._spline_slopes)


def _bind(sock: zmq.Socket, endpoint: str, timeout_s: float = 2.0) -> None:
    """bind, retrying EADDRINUSE for a while (a rebind right after close: the I/O thread
    releases the port asynchronously)."""
    end = time.monotonic() + timeout_s
    while True:
        try:
            sock.bind(endpoint)
            return
        except zmq.ZMQError as exc:
            if exc.errno != zmq.EADDRINUSE or time.monotonic() > end:
                raise
            time.sleep(0.02)


# -- process entry ----------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="nctf-frontend")
    ap.add_argument("--config", required=True)
    ap.add_argument("--runtime-dir", required=True)
    ap.add_argument("--command", default=None)
    ap.add_argument("--telemetry", default=None)
    ap.add_argument("--log-file", default=None)
    args = ap.parse_args(argv)
    C.die_with_parent()
    from controller import deploy_config
    cfg = deploy_config.load(args.config)
    z = dataclasses.replace(cfg.zmq, command=args.command or cfg.zmq.command,
                            telemetry=args.telemetry or cfg.zmq.telemetry)
    cfg = dataclasses.replace(cfg, zmq=z)
    try:
        deploy_config.check_endpoints({"command": z.command, "telemetry": z.telemetry}, bool(cfg.auth.server_key), args.config)
    except Exception as exc:  # noqa: BLE001 - ConfigError: the message says what to add
        print(f"nctf serve: {exc}", file=sys.stderr)
        return 2
    stream = logs.configure(cfg.log.level, args.log_file if args.log_file is not None else cfg.log.file)
    log = logs.get("nctf.frontend")
    # before any thread exists (zmq's I/O threads inherit it; on Linux the nice value is per thread)
    try:
        os.setpriority(os.PRIO_PROCESS, 0, cfg.rt.frontend_nice)
        log.info("frontend_nice", nice=os.getpriority(os.PRIO_PROCESS, 0))
    except OSError as exc:
        log.warning("frontend_nice_refused", nice=cfg.rt.frontend_nice, error=str(exc),
                    running_at=os.getpriority(os.PRIO_PROCESS, 0))
    if cfg.rt.frontend_cpu >= 0 and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {cfg.rt.frontend_cpu})
        except OSError as exc:
            log.warning("frontend_pin_failed", cpu=cfg.rt.frontend_cpu, error=str(exc))
    warm_up()
    try:
        fe = FrontEnd(cfg, args.runtime_dir, log, stream)
    except zmq.ZMQError as exc:
        log.error("frontend_bind_failed", error=str(exc), command=z.command, telemetry=z.telemetry)
        hint = (" (another nctf serve, or another program, holds that port: `ss -ltnp` shows which; "
                "or give --command / --telemetry another one)") if exc.errno == zmq.EADDRINUSE else ""
        print(f"nctf serve: front-end cannot bind: {exc}{hint}", file=sys.stderr)
        return 2
    except NctfError as exc:                           # a key or allow-list file: named in the message
        log.error("frontend_keys_failed", error=str(exc))
        print(f"nctf serve: {exc}", file=sys.stderr)
        return 2

    def stop(signum: int, frame: Any) -> None:  # noqa: ARG001
        fe.stop_requested = True
        fe.stop_reason = signal.Signals(signum).name
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # as the core: the second one (group + launcher) is the same stop

    def reload(signum: int, frame: Any) -> None:  # noqa: ARG001
        fe.reload_requested = True

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGHUP, reload)               # keys and allow-list: read again
    signal.signal(signal.SIGINT, signal.SIG_IGN)       # the launcher decides; Ctrl-C reaches it too
    return fe.run()


if __name__ == "__main__":
    sys.exit(main())
