"""Python client of the controller service (docs/protocol.md): commands over a DEALER
socket to the service's ROUTER, telemetry from its PUB (XPUB) socket decoded into
numpy arrays with gap detection. Not for the real-time process itself.

    with Client("tcp://127.0.0.1:5555", "tcp://127.0.0.1:5556") as c:
        c.enable(); c.step(1e-3)
        for b in c.subscribe(): print(b.k0, b.x[-1], b.gap)

A service with keys (docs/deploy.md, "Network access") needs this client's secret
certificate and the service's public one; motion then needs control:

    with Client(cmd, tlm, key="alice.key_secret", server_key="server.key") as c, c.control():
        c.enable(); c.move_to(2e-3, 0.01, 0.5)
"""

from __future__ import annotations

import contextlib
import itertools
import threading
import time
from pathlib import Path
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np
import zmq

from controller.service import protocol as P
from hal.errors import NctfError


class ServiceError(NctfError):
    """The service refused a request: `code` is one of protocol.ERROR_CODES."""

    def __init__(self, code: str, message: str, reply: dict[str, Any] | None = None) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
        self.reply = reply or {}


class ServiceTimeout(NctfError):
    pass


@dataclass
class Batch:
    """One decoded tlm message. Arrays (numpy, length n): k, t, xr, x, e, i, u_p1,
    u_p2, integral, i_ff, late, compute, flags (docs/protocol.md, "tlm"). `gap`: tlm messages lost just before this
    one (seq jump - 1)."""
    seq: int
    k0: int
    n: int
    dt: float
    gap: int
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    def __getattr__(self, name: str) -> np.ndarray:
        try:
            return self.__dict__["arrays"][name]
        except KeyError:
            raise AttributeError(name) from None


@dataclass
class Message:
    """One decoded evt or sta message (a map), with its gap count."""
    topic: str
    seq: int
    gap: int
    data: dict[str, Any]


@dataclass(frozen=True)
class CurveKeys:
    """z85 keys of a CURVE client: its own pair and the server's public key."""
    public: bytes
    secret: bytes
    server: bytes

    @classmethod
    def from_files(cls, key: str | Path, server_key: str | Path) -> "CurveKeys":
        from controller.service.auth import load_public, load_secret
        public, secret = load_secret(key)
        return cls(public, secret, load_public(server_key))

    def apply(self, sock: zmq.Socket) -> None:
        sock.curve_secretkey = self.secret
        sock.curve_publickey = self.public
        sock.curve_serverkey = self.server


class Client:
    def __init__(self, command: str = "tcp://127.0.0.1:5555", telemetry: str = "tcp://127.0.0.1:5556",
                 timeout_s: float = 2.0, ctx: zmq.Context | None = None, *,
                 key: str | Path | None = None, server_key: str | Path | None = None,
                 keys: CurveKeys | None = None) -> None:
        """`key`: this client's NAME.key_secret; `server_key`: the service's public
        certificate (both or neither; or `keys`). Without them: no CURVE (a loopback
        service without keys)."""
        if (key is None) != (server_key is None):
            raise ValueError("give both key (this client's .key_secret) and server_key (the service's .key)")
        self.keys = keys or (CurveKeys.from_files(key, server_key) if key is not None else None)
        self.command_endpoint = command
        self.telemetry_endpoint = telemetry
        self.timeout_s = float(timeout_s)
        if not (0.0 < self.timeout_s <= 3600.0):
            raise ValueError(f"timeout_s = {timeout_s!r}: must be a number of seconds in (0, 3600]")
        self._own_ctx = ctx is None
        self.ctx = ctx or zmq.Context()
        self._ids = itertools.count(1)
        self.sock: zmq.Socket | None = None
        self.sub: zmq.Socket | None = None
        self._pending: list[bytes] | None = None
        self._last_seq: dict[str, int] = {}
        self.connect()

    # -- connection ----------------------------------------------------------------------
    def connect(self) -> None:
        if self.sock is None:
            self.sock = self._dealer()

    def _dealer(self) -> zmq.Socket:
        s = self.ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        # a DEALER with no live connection (the service not up, or a refused CURVE
        # handshake) blocks in send: bound it, so that a request fails with ServiceTimeout
        s.setsockopt(zmq.SNDTIMEO, max(1, int(self.timeout_s * 1000)))
        if self.keys is not None:
            self.keys.apply(s)
        s.connect(self.command_endpoint)
        return s

    def close(self) -> None:
        for s in (self.sock, self.sub):
            if s is not None:
                s.close(0)
        self.sock = self.sub = None
        if self._own_ctx:
            self.ctx.term()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- requests ---------------------------------------------------------------------------
    def request(self, cmd: str, **args: Any) -> dict[str, Any]:
        """Send one command, wait for its reply; the result map, or ServiceError."""
        reply = self.request_raw(P.pack({"cmd": cmd, "id": (rid := next(self._ids)), **args}), rid)
        if not reply.get("ok"):
            err = reply.get("error", {})
            raise ServiceError(err.get("code", "?"), err.get("message", ""), reply)
        return reply.get("result", {})

    def request_raw(self, payload: bytes, rid: Any = None) -> dict[str, Any]:
        """Send raw bytes as a request; return the reply map (tests of bad input)."""
        assert self.sock is not None
        try:
            self.sock.send(payload)
        except zmq.Again:
            self._reconnect()
            raise ServiceTimeout(f"no connection to {self.command_endpoint} within {self.timeout_s} s "
                                 f"(not running, or it refused this client's key)") from None
        deadline = time.monotonic() + self.timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not self.sock.poll(int(left * 1000) + 1):
                self._reconnect()
                raise ServiceTimeout(f"no reply from {self.command_endpoint} within {self.timeout_s} s: the request "
                                     f"may still be executed (check status), or give the Client a longer timeout_s")
            reply = P.unpack(self.sock.recv())
            # id null: refused before the service could read the id (a large request
            # refused busy, a malformed one); this socket has only this request in flight
            # (a timed-out one's late reply went with the socket _reconnect closed)
            if rid is None or reply.get("id") == rid or (reply.get("id") is None and not reply.get("ok")):
                return reply

    def _reconnect(self) -> None:
        """The DEALER may hold a late reply: a new socket, so it cannot be mistaken later."""
        if self.sock is not None:
            self.sock.close(0)
        self.sock = None
        self.connect()

    def ping(self) -> dict[str, Any]:
        return self.request("ping")

    def status(self) -> dict[str, Any]:
        return self.request("status")

    def enable(self) -> dict[str, Any]:
        return self.request("enable")

    def disable(self) -> dict[str, Any]:
        return self.request("disable")

    def estop(self) -> dict[str, Any]:
        return self.request("estop")

    def reset(self) -> dict[str, Any]:
        return self.request("reset")

    def hold(self) -> dict[str, Any]:
        return self.request("hold")

    def stop(self) -> dict[str, Any]:
        """Decelerated stop of the present motion (docs/protocol.md)."""
        return self.request("stop")

    def acquire(self) -> dict[str, Any]:
        """Take control (`locked` if another client holds it). It lapses `lease_s` after
        this client's last request: keep it with requests, or use `control()`."""
        return self.request("acquire")

    def release(self) -> dict[str, Any]:
        return self.request("release")

    @contextlib.contextmanager
    def control(self, heartbeat_s: float | None = None) -> Iterator["Client"]:
        """Hold control for the block: acquire, a heartbeat (a ping on a socket of its own,
        same keys, every lease/4) so the lease lasts while this process lives, release.
        If the process dies, the heartbeat stops and the service stops the stage."""
        res = self.acquire()
        period_s = heartbeat_s or float(res.get("lease_s", 2.0)) / 4.0
        done = threading.Event()

        def beat() -> None:
            s = self._dealer()
            try:
                while not done.wait(period_s):
                    try:
                        s.send(P.pack({"cmd": "ping"}), zmq.NOBLOCK)
                    except zmq.Again:
                        continue                      # no connection now: the lease may lapse, as it should
                    while s.poll(0):
                        s.recv()
            finally:
                s.close(0)

        t = threading.Thread(target=beat, name="nctf-control-heartbeat", daemon=True)
        t.start()
        try:
            yield self
        finally:
            done.set()
            t.join()
            with contextlib.suppress(ServiceError, ServiceTimeout):
                self.release()

    def step(self, target_m: float) -> dict[str, Any]:
        return self.request("step", target=float(target_m))

    def move_to(self, target_m: float, v_max_m_per_s: float, a_max_m_per_s2: float) -> dict[str, Any]:
        args = {"target": float(target_m), "v_max": float(v_max_m_per_s), "a_max": float(a_max_m_per_s2)}
        return self.request("move", **args)

    def sine(self, amplitude_m: float, frequency_hz: float, cycles: float | None = None,
             offset_m: float | None = None) -> dict[str, Any]:
        args: dict[str, Any] = {"amplitude": float(amplitude_m), "frequency": float(frequency_hz)}
        if cycles is not None:
            args["cycles"] = float(cycles)
        if offset_m is not None:
            args["offset"] = float(offset_m)
        return self.request("sine", **args)

    def trajectory(self, points_m: list[float] | np.ndarray, dt_s: float) -> dict[str, Any]:
        # packed little-endian float64: the front-end checks it vectorised (docs/protocol.md)
        pts = np.ascontiguousarray(points_m, dtype="<f8").tobytes()
        return self.request("trajectory", dt=float(dt_s), points=pts)

    def controller(self, name: str, feedforward: bool | None = None) -> dict[str, Any]:
        """Switch the law; `feedforward` True/False switches the feedforward too (None: keep)."""
        if feedforward is None:
            return self.request("controller", name=name)
        return self.request("controller", name=name, feedforward=bool(feedforward))

    # -- telemetry ----------------------------------------------------------------------------
    def open_subscription(self, topics: tuple[str, ...] = ("tlm",), rcvhwm: int = 10000) -> None:
        """Connect the SUB socket now (so that nothing sent after this is missed once the
        subscription has propagated; see wait_subscribed). Called again with other
        topics, it subscribes them on the same socket (they take a moment to reach the
        service, as the first ones did)."""
        if self.sub is None:
            s = self.ctx.socket(zmq.SUB)
            s.setsockopt(zmq.LINGER, 0)
            s.setsockopt(zmq.RCVHWM, rcvhwm)
            if self.keys is not None:
                self.keys.apply(s)
            s.connect(self.telemetry_endpoint)
            self.sub = s
            self._last_seq = {}
            self._topics: set[str] = set()
        for t in topics:
            if t not in self._topics:
                self.sub.setsockopt(zmq.SUBSCRIBE, t.encode())
                self._topics.add(t)

    def wait_subscribed(self, timeout_s: float = 5.0, topics: tuple[str, ...] = ("tlm",)) -> bool:
        """Block until the first message of a subscribed topic arrives (then the
        subscription is live); it is kept for the next `subscribe()`."""
        self.open_subscription(topics)
        assert self.sub is not None
        if self.sub.poll(int(timeout_s * 1000)):
            self._pending = self.sub.recv_multipart()
            return True
        return False

    def trace(self, t_from_s: float, t_to_s: float, timeout_s: float = 30.0) -> tuple[dict[str, np.ndarray], int]:
        """The telemetry of loop times [t_from_s, t_to_s] (the service's clock: the `t0`
        of a motion's reply, tlm's `t`), and the number of tlm messages lost in it (a
        lost one is a gap in `k`). Reads the subscription until a batch reaches t_to_s;
        batches wholly before t_from_s (left in the queue from earlier) are dropped.
        Subscribe before the command (open_subscription or wait_subscribed), or the
        start is not in the queue: the trace then starts later (see its `t`).

            c.wait_subscribed()
            rep = c.move_to(2e-3, 0.01, 0.5)
            tr, lost = c.trace(rep["t0"], rep["t0"] + rep["duration_s"] + 0.5)
            print(np.abs(tr["e"]).max())

        ServiceTimeout if t_to_s is not reached within timeout_s of wall time."""
        batches: list[Batch] = []
        gaps = 0
        deadline = time.monotonic() + timeout_s
        for b in self.subscribe(("tlm",), timeout_s=timeout_s):
            if not isinstance(b, Batch):
                continue
            if b.t[-1] >= t_from_s:
                if batches:
                    gaps += b.gap
                batches.append(b)
            if b.t[-1] >= t_to_s:
                break
            if time.monotonic() >= deadline:
                raise ServiceTimeout(f"telemetry did not reach t = {t_to_s:.4f} s within {timeout_s} s "
                                     f"(last t = {b.t[-1]:.4f} s)")
        else:
            raise ServiceTimeout(f"no telemetry within {timeout_s} s while waiting for t = {t_to_s:.4f} s")
        tr = concat(batches)
        keep = (tr["t"] >= t_from_s) & (tr["t"] <= t_to_s)
        return {k: v[keep] for k, v in tr.items()}, gaps

    def subscribe(self, topics: tuple[str, ...] = ("tlm",), timeout_s: float | None = None,
                  first_timeout_s: float | None = None) -> Iterator[Batch | Message]:
        """Yield decoded messages: Batch for tlm, Message for evt/sta. Stops after
        `timeout_s` without any message (None: never); `first_timeout_s`, if given, is
        the wait for the first message instead (a subscription takes a moment to reach
        the service: the first wait may be longer than the gaps of a live stream).
        Topics not yet subscribed are subscribed now (they take a moment to arrive);
        every topic the socket carries is yielded (those of an earlier open_subscription too)."""
        self.open_subscription(topics)
        assert self.sub is not None
        sub = self.sub
        wait_s = first_timeout_s if first_timeout_s is not None else timeout_s
        while True:
            frames = getattr(self, "_pending", None)
            self._pending = None
            if frames is None:
                if not sub.poll(None if wait_s is None else int(wait_s * 1000)):
                    return
                frames = sub.recv_multipart()
            wait_s = timeout_s
            yield self._decode(frames)

    def _decode(self, frames: list[bytes]) -> Batch | Message:
        topic = frames[0].decode()
        if topic == "tlm":
            m = P.decode_tlm(frames[1])
            seq = int(m["seq"])
            gap = self._gap(topic, seq)
            arrays = {k: v for k, v in m.items() if isinstance(v, np.ndarray)}
            return Batch(seq=seq, k0=int(m["k0"]), n=int(m["n"]), dt=float(m["dt"]), gap=gap, arrays=arrays)
        data = P.unpack(frames[1])
        seq = int(data.get("seq", -1))
        return Message(topic=topic, seq=seq, gap=self._gap(topic, seq), data=data)

    def _gap(self, topic: str, seq: int) -> int:
        last = self._last_seq.get(topic)
        self._last_seq[topic] = seq
        if last is None:
            return 0
        return max(0, seq - last - 1)


def concat(batches: list[Batch]) -> dict[str, np.ndarray]:
    """Join batches into one trace (arrays in tick order)."""
    if not batches:
        return {}
    names = batches[0].arrays.keys()
    return {n: np.concatenate([b.arrays[n] for b in batches]) for n in names}
