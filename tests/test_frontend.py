"""Issue 11, the front-end's side, as processes (`nctf serve` on the sim backend, the
overrun fault off as in the other subprocess tests): a client that floods gets `busy`
and everyone is answered; a subscriber that does not read loses only its own messages;
a subscription flood is ignored; the front-end can die and come back while the core
holds the stage. No timing assertions; generous timeouts."""

from __future__ import annotations

import os
import signal
import socket
import time

import msgpack
import numpy as np
import pytest
import zmq

try:
    from tests.test_service_subprocess import Server
except ImportError:  # pragma: no cover
    from test_service_subprocess import Server

from controller.service.client import Client, ServiceError
from controller.service import protocol as P


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def wait_for(pred, timeout_s, what):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def test_a_flooding_client_gets_busy_and_every_request_is_answered(tmp_path):
    srv = Server(tmp_path)
    ctx = zmq.Context()
    try:
        s = ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        s.connect(srv.command)
        n = 600                                          # far beyond the burst of 50 at 200/s
        for j in range(n):
            s.send(msgpack.packb({"cmd": "ping", "id": j}))
        replies = []
        while len(replies) < n and s.poll(10000):
            replies.append(msgpack.unpackb(s.recv()))
        assert len(replies) == n                         # all answered: ok or busy
        codes = [r["error"]["code"] for r in replies if not r["ok"]]
        assert codes and set(codes) == {P.BUSY}
        assert sum(r["ok"] for r in replies) >= 50
        # a refusal sent before validation still names its request: the client can match it
        assert sorted(r["id"] for r in replies) == list(range(n))
        # another client is not affected by the first one's limit
        with Client(srv.command, srv.telemetry, timeout_s=10) as c:
            st = c.status()
            assert st["state"] == "inactive" and st["frontend"]["busy"] == len(codes)
        # the Python client polling in a tight loop gets ServiceError busy, not a timeout
        with Client(srv.command, srv.telemetry, timeout_s=10) as c:
            with pytest.raises(ServiceError) as ei:
                for _ in range(1000):
                    c.status()
            assert ei.value.code == P.BUSY and "requests/s" in ei.value.message
        # a REQ client that sends two frames gets the bad_request (it needs the delimiter back)
        r = ctx.socket(zmq.REQ)
        r.setsockopt(zmq.LINGER, 0)
        r.connect(srv.command)
        r.send_multipart([msgpack.packb({"cmd": "ping", "id": 7}), b"x"])
        assert r.poll(10000), "no reply to a two-frame REQ request"
        rep = msgpack.unpackb(r.recv())
        assert rep["error"]["code"] == P.BAD_REQUEST and "one msgpack frame" in rep["error"]["message"]
    finally:
        ctx.destroy(0)
        srv.stop()


def test_an_estop_gets_past_every_load_limit(tmp_path):
    """The client, rate and queue limits protect the service; they must never keep a stop
    out. A client over its rate and a new client beyond max_clients both stop the stage.
    (Generous timeouts: a starved front-end answers late, which is not what this is about.)"""
    try:
        from tests.test_service_subprocess import sim_config
    except ImportError:  # pragma: no cover
        from test_service_subprocess import sim_config
    cfg = sim_config(tmp_path)
    cfg.write_text(cfg.read_text().replace("[zmq]\n", "[zmq]\nmax_clients = 4\nclient_burst = 10\nclient_rate_hz = 50.0\n", 1))
    srv = Server(tmp_path)
    ctx = zmq.Context()
    rc = None

    def dealer():
        d = ctx.socket(zmq.DEALER)
        d.setsockopt(zmq.LINGER, 0)
        d.connect(srv.command)
        return d

    def moving(c):
        c.reset() if c.status()["state"] == "fault" else None
        c.enable()
        c.sine(0.2e-3, 1.0)
        wait_for(lambda: abs(c.status()["i"]) > 0.0, 30, "current in the coil")

    try:
        with Client(srv.command, srv.telemetry, timeout_s=30) as c:         # client 1 of 4
            moving(c)
            # a client over its rate: busy for a ping, an estop still goes through
            a = dealer()                                                  # client 2
            for j in range(100):
                a.send(msgpack.packb({"cmd": "ping", "id": j}))
            codes = []
            while len(codes) < 100 and a.poll(30000):
                r = msgpack.unpackb(a.recv())
                codes.append("ok" if r["ok"] else r["error"]["code"])
            assert P.BUSY in codes
            a.send(msgpack.packb({"cmd": "estop", "id": "stop-1"}))
            assert a.poll(30000)
            r = msgpack.unpackb(a.recv())
            assert r["ok"] and r["id"] == "stop-1", r
            st = wait_for(lambda: (lambda s: s if s["state"] == "fault" else None)(c.status()), 30, "the estop")
            assert st["fault"] == "estop" and st["i"] == 0.0
            moving(c)
            # max_clients: two more clients fill the table, a fifth one gets busy for a ping ...
            others = [dealer(), dealer()]                                 # clients 3, 4
            for d in others:
                d.send(msgpack.packb({"cmd": "ping", "id": 0}))
                assert d.poll(30000) and msgpack.unpackb(d.recv())["ok"]
            late = dealer()
            late.send(msgpack.packb({"cmd": "ping", "id": 1}))
            assert late.poll(30000)
            r = msgpack.unpackb(late.recv())
            assert not r["ok"] and r["error"]["code"] == P.BUSY and "max_clients" in r["error"]["message"]
            # ... and its estop stops the stage
            late.send(msgpack.packb({"cmd": "estop", "id": 2}))
            assert late.poll(30000)
            r = msgpack.unpackb(late.recv())
            assert r["ok"] and r["id"] == 2, r
            st = wait_for(lambda: (lambda s: s if s["state"] == "fault" else None)(c.status()), 30, "the estop")
            assert st["fault"] == "estop" and st["i"] == 0.0
        rc = srv.stop()
    finally:
        ctx.destroy(0)
        if srv.proc.poll() is None:
            srv.proc.kill()
    assert rc == 0


def test_a_subscriber_that_does_not_read_loses_only_its_own_messages(tmp_path):
    srv = Server(tmp_path)
    ctx = zmq.Context()
    try:
        stuck = ctx.socket(zmq.SUB)                      # never reads; tiny buffers fill at once
        stuck.setsockopt(zmq.RCVHWM, 1)
        stuck.setsockopt(zmq.RCVBUF, 4096)
        stuck.setsockopt(zmq.SUBSCRIBE, b"")
        stuck.connect(srv.telemetry)
        good = Client(srv.command, srv.telemetry, timeout_s=10, ctx=ctx)
        assert good.wait_subscribed()
        good.enable()
        good.sine(0.2e-3, 1.0)
        batches = []
        for b in good.subscribe(("tlm",), timeout_s=5):
            batches.append(b)
            if len(batches) >= 800:                      # 8 s of telemetry
                break
        assert len(batches) == 800
        assert sum(b.gap for b in batches[1:]) == 0      # the healthy subscriber lost nothing
        seqs = []
        end = time.monotonic() + 20.0                    # generous: at load 15 what was queued came in over >1 s
        while time.monotonic() < end and stuck.poll(2000):  # the stuck one reads at last: it sees its gap
            topic, payload = stuck.recv_multipart()
            if topic == b"tlm":
                seqs.append(P.decode_tlm(payload)["seq"])
                if len(seqs) > 1 and seqs[-1] - seqs[-2] > 1:
                    break
        assert len(seqs) > 1 and np.any(np.diff(seqs) > 1), seqs[:20]
        good.close()
    finally:
        ctx.destroy(0)
        srv.stop()


def test_a_subscription_flood_is_ignored(tmp_path):
    srv = Server(tmp_path)
    ctx = zmq.Context()
    try:
        x = ctx.socket(zmq.XSUB)
        x.connect(srv.telemetry)
        for j in range(20_000):
            x.send(b"\x01" + f"junk-{j}".encode())
        with Client(srv.command, srv.telemetry, timeout_s=10, ctx=ctx) as c:
            # ZeroMQ's own pipe limit drops part of the flood; what arrives is read and ignored
            wait_for(lambda: c.status()["frontend"]["subscriptions_ignored"] > 1000, 20, "the flood to arrive")
            seen = -1
            while (now := c.status()["frontend"]["subscriptions_ignored"]) != seen:
                seen = now
                time.sleep(0.5)
            st = c.status()
            assert st["state"] == "inactive" and st["frontend"]["subscriptions"] == 0   # none applied
            assert c.wait_subscribed()                   # a real subscription still works
            assert c.status()["frontend"]["subscriptions"] == 1
    finally:
        ctx.destroy(0)
        srv.stop()


def test_the_front_end_dies_the_core_holds_a_new_front_end_takes_over(tmp_path):
    cmd_ep, tlm_ep = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    srv = Server(tmp_path, "--command", cmd_ep, "--telemetry", tlm_ep)
    try:
        with Client(cmd_ep, tlm_ep, timeout_s=10) as c:
            c.enable()
            c.move_to(0.1e-3, 5e-3, 0.1)
            wait_for(lambda: c.status()["trajectory_done"], 10, "the move to end")
            # settled to well inside 100 nm (ts(100 nm) of a move is ~0.3 s; generous for a busy machine)
            wait_for(lambda: abs(c.status()["e"]) < 20e-9, 20, "the stage to settle")
            time.sleep(0.5)
            st0 = c.status()
            fe_pid = srv.find("frontend_started")["pid"]   # not in status: a pid tells a client nothing it needs
        os.kill(fe_pid, signal.SIGKILL)
        # the launcher starts a new front-end on the same endpoints; the core held the stage
        ev = wait_for(lambda: len([e for e in srv.events() if e.get("event") == "frontend_started"]) >= 2, 30,
                      "a new front-end")
        assert ev
        with Client(cmd_ep, tlm_ep, timeout_s=10) as c:
            st1 = wait_for(lambda: _status_or_none(c), 30, "the new front-end to answer")
            assert srv.find("frontend_started")["pid"] != fe_pid
            assert st1["state"] == "active" and st1["fault"] == "none"
            # the loop stayed closed on the same reference: the position is held. Not to
            # the paper's 100 nm band: a fresh Python front-end starting on a busy 2-core
            # machine costs the core overruns of tens of ms, which move the table by up
            # to ~0.2 um (seen 0.13-0.19 um in CI with a CPU hog); an open loop or a lost
            # reference would be mm.
            assert abs(st1["x"] - st0["x"]) < 1e-6 and st1["xr"] == st0["xr"]
            assert st1["ticks_run"] > st0["ticks_run"]
            c.move_to(0.0, 5e-3, 0.1)                    # and it takes commands again
    finally:
        assert srv.stop() == 0


def _status_or_none(c):
    try:
        return c.status()
    except Exception:  # noqa: BLE001 - not yet answering
        return None


def test_a_100k_point_trajectory_over_the_wire_is_played_and_refused_when_inactive(tmp_path):
    """Packed points (Client.trajectory): refused `wrong_state` while inactive before the
    points are looked at; accepted while active, the spline made by the front-end and
    played by the core: the reference passes through the points."""
    srv = Server(tmp_path)
    try:
        with Client(srv.command, srv.telemetry, timeout_s=20) as c:
            pts = 5e-6 * np.sin(np.linspace(0.0, 2 * np.pi, 100_000))      # 5 um, 40 s at dt = 0.4 ms
            try:
                c.trajectory(pts, 4e-4)
                raise AssertionError("accepted while inactive")
            except Exception as exc:  # noqa: BLE001
                assert getattr(exc, "code", "") == "wrong_state", exc
            c.enable()
            res = c.trajectory(pts, 4e-4)
            assert abs(res["duration_s"] - 99_999 * 4e-4) < 1e-9
            assert c.wait_subscribed()
            seen = []
            for b in c.subscribe(("tlm",), timeout_s=5):
                seen.append(b)
                if len(seen) >= 100:                  # 1 s of the trajectory
                    break
            xr = np.concatenate([b.xr for b in seen])
            t = np.concatenate([b.t for b in seen]) - res["t0"]
            inside = (t > 0) & (t < res["duration_s"])
            assert inside.sum() > 1000
            expect = np.interp(t[inside] / 4e-4, np.arange(pts.size), pts)
            assert np.max(np.abs(xr[inside] - expect)) < 1e-9        # the spline passes through the points
            assert c.status()["trajectory"] == "buffered"
    finally:
        assert srv.stop() == 0


def test_an_estop_is_served_before_the_requests_that_came_with_it():
    """The front-end takes what one poll found as a batch: an estop in it goes first (a
    100k-point trajectory before it would hold it for its spline), the rest in order."""
    from controller.service.frontend import FrontEnd
    fe = object.__new__(FrontEnd)                       # only handle_batch's own logic
    served = []
    fe.handle = lambda frames, now_s: served.append(msgpack.unpackb(frames[-1].bytes)["id"])
    pts = np.linspace(0.0, 1e-3, 100_000)
    reqs = [{"cmd": "trajectory", "id": "traj", "args": {"points": pts.tobytes(), "dt": 1e-3}},
            {"cmd": "status", "id": "st"}, {"cmd": "estop", "id": "stop"}, {"cmd": "ping", "id": "p"},
            {"cmd": "estop", "id": "stop2"}]
    batch = [[zmq.Frame(b"client"), zmq.Frame(msgpack.packb(r))] for r in reqs]
    fe.handle_batch(batch, 0.0)
    assert served == ["stop", "stop2", "traj", "st", "p"]


def test_a_taken_port_is_refused_before_the_core_starts(tmp_path):
    """A second `nctf serve` on a port in use stops before its core configures anything
    (before, the core configured the devices and only the front-end then failed)."""
    try:
        from tests.test_service_subprocess import NCTF, ROOT, sim_config
    except ImportError:  # pragma: no cover
        from test_service_subprocess import NCTF, ROOT, sim_config
    import subprocess
    holder = socket.socket()
    holder.bind(("127.0.0.1", 0))
    holder.listen(1)
    port = holder.getsockname()[1]
    log = tmp_path / "serve.log"
    try:
        r = subprocess.run(NCTF + ["serve", "--config", str(sim_config(tmp_path)), "--command", f"tcp://127.0.0.1:{port}",
                                   "--telemetry", "tcp://127.0.0.1:*", "--log-file", str(log)],
                           cwd=ROOT, capture_output=True, text=True, timeout=120)
    finally:
        holder.close()
    assert r.returncode == 2, r.stderr
    assert f"the command endpoint tcp://127.0.0.1:{port} is in use" in r.stderr and "no device touched" in r.stderr
    assert "Traceback" not in r.stderr
    assert not log.exists() or "core" not in log.read_text()       # no core was started
