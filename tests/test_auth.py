"""Issue 12: who may watch, who may move the stage. Over real sockets, as an attacker
would try it: `nctf serve` (sim backend) with CURVE keys and an allow-list, clients
with no key, a wrong key, an unknown key and a revoked key; an observer; two
operators; the controlling client killed mid-sine; the fuzz through an authenticated
connection; a key revoked on SIGHUP; another local user at the core's channel. No
timing assertions: generous timeouts only."""

from __future__ import annotations

import os
import random
import re
import signal
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq
import zmq.auth

from controller.deploy_config import is_local_endpoint
from controller.loop.trajectory import Move, Pva, Sine, Stop, stop_deceleration
from controller.service.client import Client, CurveKeys, Message, ServiceError, ServiceTimeout, concat
from controller.service import auth as A
from controller.service import protocol as P
from controller import deploy_config
from hal.errors import ConfigError

try:
    from tests.test_fuzz import fuzz_request, is_valid
    from tests.test_service_subprocess import ROOT, Server, sim_config
except ImportError:  # pragma: no cover
    from test_fuzz import fuzz_request, is_valid
    from test_service_subprocess import ROOT, Server, sim_config


# -- endpoints and config -------------------------------------------------------------------------
@pytest.mark.parametrize("ep, local", [
    ("tcp://127.0.0.1:5555", True), ("tcp://127.0.0.1:*", True), ("tcp://127.8.0.3:1", True),
    ("tcp://localhost:5555", True), ("tcp://[::1]:5555", True), ("tcp://lo:5555", True),
    ("ipc:///run/nctf/cmd", True), ("inproc://x", True),
    ("tcp://0.0.0.0:5555", False), ("tcp://*:5555", False), ("tcp://192.168.1.20:5555", False),
    ("tcp://eth0:5555", False), ("tcp://stage-pc.lab:5555", False), ("tcp://[::]:5555", False),
    ("tcp://10.0.0.1;127.0.0.1:5555", True), ("ws://127.0.0.1:80", False), ("pgm://eth0;239.1.1.1:5555", False),
])
def test_which_endpoints_are_local(ep, local):
    assert is_local_endpoint(ep) is local


@pytest.mark.parametrize("ep, words", [
    ("tcp://127.0.0.1:99999", "not a TCP port"), ("tcp://127.0.0.1:65536", "not a TCP port"),
    ("tcp://127.0.0.1:55x", "not a TCP port"), ("tcp://127.0.0.1", "HOST:PORT"), ("tcp://:5555", "HOST:PORT"),
    ("udp://127.0.0.1:5555", "tcp://HOST:PORT or ipc://PATH"), ("ipc://", "no path"),
])
def test_a_malformed_endpoint_is_refused_naming_it_keys_or_not(ep, words):
    """libzmq binds tcp://127.0.0.1:99999 to some other port without a word: a client
    then finds nothing where the config says."""
    for keyed in (False, True):
        with pytest.raises(ConfigError) as e:
            deploy_config.check_endpoints({"command": ep}, keyed, "x.toml")
        assert f"[zmq] command = {ep!r}" in str(e.value) and words in str(e.value)
    deploy_config.check_endpoints({"command": "tcp://127.0.0.1:*", "telemetry": "ipc:///tmp/t"}, False, "x.toml")


def test_a_port_already_taken_is_a_clear_start_up_error(tmp_path):
    ctx = zmq.Context()
    holder = ctx.socket(zmq.REP)
    port = holder.bind_to_random_port("tcp://127.0.0.1")
    try:
        r = subprocess.run([sys.executable, "-m", "tools.cli", "serve", "--config", str(sim_config(tmp_path)),
                            "--command", f"tcp://127.0.0.1:{port}", "--telemetry", "tcp://127.0.0.1:*",
                            "--seconds", "5", "--no-rt"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    finally:
        holder.close(0)
        ctx.term()
    assert r.returncode == 2, r.stderr[-2000:]
    # refused by the launcher before the core starts (test_frontend.py: no device touched)
    line = [ln for ln in r.stderr.splitlines() if "is in use" in ln]
    assert line and f"tcp://127.0.0.1:{port} is in use" in line[0] and "ss -ltnp" in line[0]


def test_a_non_loopback_bind_without_keys_is_refused_saying_what_to_add(tmp_path):
    ok = sim_config(tmp_path)                           # the tests' copy of config/sim.toml
    cfg = tmp_path / "c.toml"
    cfg.write_text(ok.read_text().replace('command = "tcp://127.0.0.1:5555"', 'command = "tcp://0.0.0.0:5555"'))
    with pytest.raises(ConfigError) as e:
        deploy_config.load(cfg)
    msg = str(e.value)
    assert "[zmq] command = 'tcp://0.0.0.0:5555'" in msg and "server_key" in msg and "clients" in msg
    assert "nctf keys new" in msg
    # the command line says the same and starts nothing
    r = subprocess.run([sys.executable, "-m", "tools.cli", "serve", "--config", str(cfg)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "server_key" in r.stderr
    # and an override of a loopback config on the command line is refused too
    r = subprocess.run([sys.executable, "-m", "tools.cli", "serve", "--config", str(ok), "--command",
                        "tcp://0.0.0.0:0", "--telemetry", "tcp://127.0.0.1:*", "--seconds", "5"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not a loopback address" in r.stderr, r.stderr[-2000:]


def test_keys_are_standard_zmq_certificates_and_the_secret_is_0600(tmp_path):
    d = tmp_path / "keys"
    r = subprocess.run([sys.executable, "-m", "tools.cli", "keys", "new", "alice", "--dir", str(d)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    pub, sec = d / "alice.key", d / "alice.key_secret"
    assert stat.S_IMODE(sec.stat().st_mode) == 0o600 and stat.S_IMODE(d.stat().st_mode) == 0o700
    public, secret = zmq.auth.load_certificate(sec)           # pyzmq's reader, not ours
    assert zmq.auth.load_certificate(pub) == (public, None)
    assert zmq.curve_public(secret) == public                   # a real key pair
    assert public.decode() in r.stdout and secret.decode() not in r.stdout
    r2 = subprocess.run([sys.executable, "-m", "tools.cli", "keys", "new", "alice", "--dir", str(d)], cwd=ROOT,
                        capture_output=True, text=True, timeout=60)
    assert r2.returncode == 2 and "never overwritten" in r2.stderr
    os.chmod(sec, 0o644)
    with pytest.raises(ConfigError, match="chmod 600"):
        A.load_secret(sec)


def test_the_allow_list_is_checked_strictly(tmp_path):
    A.new_key_pair(tmp_path, "a")
    f = tmp_path / "allow.toml"
    f.write_text('[clients.a]\nrole = "admin"\npublic_key = "a.key"\n')
    with pytest.raises(ConfigError, match=r"\[clients.a\].*role.*'admin'"):
        A.load_allow_list(f)
    f.write_text('[clients.a]\nrole = "operator"\npublic_key = "a.key"\ncolour = 1\n')
    with pytest.raises(ConfigError, match="unknown key 'colour'"):
        A.load_allow_list(f)
    f.write_text('[clients.a]\nrole = "operator"\npublic_key = "not-a-key"\n')
    with pytest.raises(ConfigError, match="z85"):
        A.load_allow_list(f)
    f.write_text('[clients.a]\nrole = "operator"\npublic_key = "a.key"\n[clients.b]\nrole = "observer"\n'
                 'public_key = "a.key"\n')
    with pytest.raises(ConfigError, match="same public key"):
        A.load_allow_list(f)
    f.write_text('[clients.a]\nrole = "operator"\npublic_key = "a.key"\nrevoked = true\n')
    assert A.load_allow_list(f) == {}


# -- control and the safe stop, without sockets -----------------------------------------------------
def test_control_one_holder_renewed_by_requests_lapses_after_the_lease():
    c = A.Control(lease_s=2.0)
    alice, bob = A.Principal("alice", A.OPERATOR), A.Principal("bob", A.OPERATOR)
    assert c.acquire(alice, "10.0.0.5", 0.0) == ""
    assert "held by 'alice'" in c.acquire(bob, "10.0.0.6", 1.0)
    c.touch(alice, 1.9)
    assert c.expired(3.8) is None                       # renewed at 1.9
    assert c.expired(4.0) == alice and c.holder is None  # 2.1 s after the last request
    assert c.acquire(bob, "10.0.0.6", 4.1) == ""
    assert not c.release(alice) and c.release(bob)
    d = c.describe(None, 5.0)
    assert d == {"held": False, "lease_s": 2.0, "you": False}


def _play(seg, t0, t1, dt=400e-6):
    out, ps, vs = Pva(), [], []
    for t in np.arange(t0, t1, dt):
        seg.pva(t, out)
        ps.append(out.p_m)
        vs.append(out.v_m_per_s)
    return np.array(ps), np.array(vs)


def test_the_safe_stop_decelerates_continuously_and_stays_inside_the_motion():
    # mid-cruise of a 10 mm move at 50 mm/s, 1 m/s^2: stops before the target
    mv = Move(0.0, 10e-3, 0.05, 1.0, 0.0)
    t = 0.1                                              # cruising
    now = Pva()
    mv.pva(t, now)
    a = stop_deceleration(now.p_m, now.v_m_per_s, 0.5, mv, 20e-3)
    assert a == 1.0                                      # the move's own deceleration
    st = Stop(now.p_m, now.v_m_per_s, a, t)
    p, v = _play(st, t, t + 0.2)
    assert abs(p[0] - now.p_m) < 1e-15 and abs(v[0] - now.v_m_per_s) < 1e-15   # no jump in xr or xr'
    assert np.all(np.diff(p) >= 0) and np.all(np.diff(v) <= 1e-15)             # decelerating, never back
    assert p[-1] == pytest.approx(now.p_m + now.v_m_per_s ** 2 / (2 * a)) and v[-1] == 0.0
    assert p[-1] <= mv.final_m
    # a sine: at its fastest point, stops inside its envelope
    sn = Sine(1e-3, 1e-3, 0.5, 0.0)
    sn.pva(0.0, now)
    a = stop_deceleration(now.p_m, now.v_m_per_s, 0.0, sn, 20e-3)
    st = Stop(now.p_m, now.v_m_per_s, a, 0.0)
    assert 0.0 <= st.final_m <= 2e-3
    # near the soft travel: harder, to stop inside it
    a = stop_deceleration(19.9e-3, 0.1, 0.5, Stop(0, 0, 1, 0), 20e-3)
    assert Stop(19.9e-3, 0.1, a, 0.0).final_m <= 20e-3 + 1e-12 and a > 0.5


# -- over real sockets -------------------------------------------------------------------------------
class Keys:
    def __init__(self, d: Path) -> None:
        self.d = d
        for name in ("server", "alice", "bob", "olga", "mallory", "rev"):
            A.new_key_pair(d, name)
        self.server_pub = zmq.auth.load_certificate(d / "server.key")[0]

    def client(self, name: str) -> CurveKeys:
        pub, sec = zmq.auth.load_certificate(self.d / f"{name}.key_secret")
        return CurveKeys(pub, sec, self.server_pub)

    def write_allow(self, revoked: tuple[str, ...] = ("rev",)) -> None:
        roles = {"alice": "operator", "bob": "operator", "olga": "observer", "rev": "operator"}
        text = "".join(f'[clients.{n}]\nrole = "{r}"\npublic_key = "{n}.key"\n'
                       + ("revoked = true\n" if n in revoked else "") for n, r in roles.items())
        (self.d / "clients.toml").write_text(text)


def keyed_server(tmp_path: Path, lease_s: float = 1.0, rate_hz: float = 200.0) -> tuple[Server, Keys]:
    keys = Keys(tmp_path / "keys")
    keys.write_allow()
    sim_config(tmp_path)                                # the test config; then [auth] and a rate limit added
    cfg = tmp_path / "sim.toml"
    text = cfg.read_text().replace("[zmq]\n", f"[zmq]\nclient_rate_hz = {rate_hz}\nclient_burst = 1000\n", 1)
    text = text.replace("[log]\n", f'[auth]\nserver_key = "{keys.d / "server.key_secret"}"\n'
                                   f'clients = "{keys.d / "clients.toml"}"\nlease_s = {lease_s}\n\n[log]\n', 1)
    cfg.write_text(text)
    return Server(tmp_path), keys


def raw_dealer(ctx, endpoint, keys: CurveKeys | None = None, server_pub: bytes | None = None):
    s = ctx.socket(zmq.DEALER)
    s.setsockopt(zmq.LINGER, 0)
    if keys is not None:
        keys.apply(s)
    if server_pub is not None:
        s.curve_serverkey = server_pub
    s.connect(endpoint)
    return s


def no_reply(sock, req, wait_ms=1500) -> bool:
    """Nothing comes back: the request cannot even be queued (a DEALER with no
    connection after a refused handshake), or it is never answered."""
    try:
        sock.send(msgpack.packb(req), zmq.NOBLOCK)
    except zmq.Again:
        return not sock.poll(wait_ms)
    return not sock.poll(wait_ms)


def no_telemetry(ctx, endpoint, keys: CurveKeys | None, wait_ms=1500) -> bool:
    s = ctx.socket(zmq.SUB)
    s.setsockopt(zmq.LINGER, 0)
    if keys is not None:
        keys.apply(s)
    s.setsockopt(zmq.SUBSCRIBE, b"")
    s.connect(endpoint)
    got = s.poll(wait_ms)
    s.close(0)
    return not got


def test_no_key_a_wrong_key_an_unknown_key_a_revoked_key_get_nothing(tmp_path):
    srv, keys = keyed_server(tmp_path)
    ctx = zmq.Context()
    try:
        with Client(srv.command, srv.telemetry, timeout_s=10, keys=keys.client("alice")) as alice:
            assert alice.status()["state"] == "inactive"
            assert alice.wait_subscribed(10)               # a good key gets telemetry
            before = alice.status()
        wrong_server = zmq.curve_keypair()[0]
        attempts = {
            "no key": (raw_dealer(ctx, srv.command), None),
            "wrong server key": (raw_dealer(ctx, srv.command, keys.client("alice"), wrong_server),
                                 CurveKeys(keys.client("alice").public, keys.client("alice").secret, wrong_server)),
            "alice's public key without her secret": (
                raw_dealer(ctx, srv.command, CurveKeys(keys.client("alice").public, keys.client("mallory").secret,
                                                       keys.server_pub)),
                CurveKeys(keys.client("alice").public, keys.client("mallory").secret, keys.server_pub)),
            "unknown key": (raw_dealer(ctx, srv.command, keys.client("mallory")), keys.client("mallory")),
            "revoked key": (raw_dealer(ctx, srv.command, keys.client("rev")), keys.client("rev")),
        }
        for what, (sock, k) in attempts.items():
            for req in ({"cmd": "enable"}, {"cmd": "estop"}, {"cmd": "status"}):
                assert no_reply(sock, req), f"{what}: {req} was answered"
            assert no_telemetry(ctx, srv.telemetry, k), f"{what}: got telemetry"
        # the client library says so in its timeout instead of hanging in send
        with Client(srv.command, srv.telemetry, timeout_s=2, keys=keys.client("mallory")) as m:
            for _ in range(2):
                with pytest.raises(ServiceTimeout):
                    m.status()
        with Client(srv.command, srv.telemetry, timeout_s=10, keys=keys.client("alice")) as alice:
            after = alice.status()
        # nothing reached the front-end's request handling, nothing reached the core
        assert after["state"] == "inactive" and after["fault"] == "none"
        assert after["requests"] == before["requests"]
        assert after["frontend"]["requests"] == before["frontend"]["requests"] + 1   # alice's own status
    finally:
        ctx.destroy(0)
        assert srv.stop() == 0
    log = srv.log.read_text()
    for name in ("server", "alice", "mallory", "rev"):           # no secret key anywhere in the log
        assert zmq.auth.load_certificate(keys.d / f"{name}.key_secret")[1].decode() not in log


def test_roles_control_audit_and_estop(tmp_path):
    srv, keys = keyed_server(tmp_path, lease_s=5.0)
    try:
        with Client(srv.command, srv.telemetry, timeout_s=10, keys=keys.client("olga")) as olga, \
                Client(srv.command, srv.telemetry, timeout_s=10, keys=keys.client("alice")) as alice, \
                Client(srv.command, srv.telemetry, timeout_s=10, keys=keys.client("bob")) as bob:
            st = olga.status()
            assert st["client"] == {"name": "olga", "role": "observer"} and st["control"]["held"] is False
            assert "pid" not in st["frontend"]
            assert olga.wait_subscribed(10)                            # an observer watches
            for cmd, args in (("enable", {}), ("acquire", {}), ("move", {"target": 1e-3, "v_max": 0.01, "a_max": 0.5}),
                              ("trajectory", {"dt": 1e-3, "points": np.zeros(100_000).tobytes()})):
                with pytest.raises(ServiceError) as e:
                    olga.request(cmd, **args)
                assert e.value.code == P.FORBIDDEN and "observer" in e.value.message
            with pytest.raises(ServiceError) as e:
                alice.enable()                                         # an operator without control
            assert e.value.code == P.LOCKED and "acquire" in e.value.message
            assert alice.acquire()["holder"] == "alice"
            with pytest.raises(ServiceError) as e:
                bob.acquire()                                          # two operators cannot both hold it
            assert e.value.code == P.LOCKED and "'alice'" in e.value.message
            with pytest.raises(ServiceError) as e:
                bob.step(1e-6)
            assert e.value.code == P.LOCKED
            assert bob.status()["control"] == {"held": True, "lease_s": 5.0, "you": False, "holder": "alice",
                                               "lapses_in_s": pytest.approx(5.0, abs=5.0), "enforced": True}
            alice.enable()
            alice.move_to(0.2e-3, 5e-3, 0.1)
            # estop from an observer is accepted; reset needs the holder
            olga.estop()
            assert olga.status()["fault"] == "estop"
            with pytest.raises(ServiceError) as e:
                bob.reset()
            assert e.value.code == P.LOCKED
            alice.reset()
            assert alice.status()["state"] == "inactive"
            assert alice.release()["released"] is True
            assert bob.acquire()["holder"] == "bob"
            bob.release()
    finally:
        assert srv.stop() == 0
    audit = [e for e in srv.events() if e.get("event") == "audit"]
    seen = {(e["client"], e["cmd"], e["outcome"]) for e in audit}
    assert {("olga", "enable", "forbidden"), ("alice", "enable", "locked"), ("alice", "acquire", "ok"),
            ("bob", "acquire", "locked"), ("alice", "enable", "ok"), ("alice", "move", "ok"), ("olga", "estop", "ok"),
            ("bob", "reset", "locked"), ("alice", "reset", "ok"), ("olga", "trajectory", "forbidden")} <= seen
    assert all(e["address"].startswith("127.0.0.1") and e["role"] in A.ROLES for e in audit)
    # queries are counted, not logged one by one
    summary = [e for e in srv.events() if e.get("event") == "audit_summary"]
    assert summary and summary[-1]["clients"]["olga"]["queries"] >= 2


CONTROLLER_SCRIPT = """
import sys, time
from controller.service.client import Client
cmd, tlm, key, server = sys.argv[1:5]
with Client(cmd, tlm, timeout_s=10, key=key, server_key=server) as c, c.control():
    c.enable()
    time.sleep(1.0)
    c.sine(1e-3, 0.5, offset_m=0.0)
    print("running", flush=True)
    time.sleep(600)
"""


def test_the_controlling_client_killed_mid_sine_brings_a_decelerated_stop(tmp_path):
    srv, keys = keyed_server(tmp_path, lease_s=1.0)
    try:
        with Client(srv.command, srv.telemetry, timeout_s=10, keys=keys.client("olga")) as olga:
            olga.open_subscription(("tlm", "evt"), rcvhwm=100000)
            assert olga.wait_subscribed(10)
            p = subprocess.Popen([sys.executable, "-c", CONTROLLER_SCRIPT, srv.command, srv.telemetry,
                                  str(keys.d / "alice.key_secret"), str(keys.d / "server.key")], cwd=ROOT,
                                 stdout=subprocess.PIPE, text=True)
            assert p.stdout.readline().strip() == "running"
            time.sleep(1.5)                                # the lease is renewed by the heartbeat meanwhile
            assert olga.status()["control"]["held"] and olga.status()["trajectory"] == "sine"
            p.kill()
            p.wait()
            batches, lost, lost_t = [], None, None
            end = time.monotonic() + 30
            for m in olga.subscribe(timeout_s=5):
                if isinstance(m, Message):
                    if m.topic == "evt" and m.data.get("kind") == "control" and m.data.get("event") == "lost":
                        lost, lost_t = m.data, time.monotonic()
                else:
                    batches.append(m)
                if (lost_t is not None and time.monotonic() > lost_t + 3.0) or time.monotonic() > end:
                    break
            assert lost is not None and lost["holder"] == "alice" and "lease" in lost["reason"]
            st = olga.status()
            assert st["state"] == "active" and st["fault"] == "none" and st["control"]["held"] is False
            assert st["trajectory"] == "stop" and st["trajectory_done"]
        tr = concat(batches)
        xr = tr["xr"]
        v = np.diff(xr) / np.diff(tr["t"])                 # over real loop time (overruns skip ticks)
        # the sine (peak 1 mm x 2 pi 0.5 Hz = 3.14 mm/s) ended in a stop: the reference never
        # faster than the sine was, at rest at the end, inside the sine's envelope, the stage on it
        assert np.max(np.abs(v)) <= 2 * np.pi * 0.5 * 1e-3 * (1 + 1e-9)
        assert np.all(np.abs(v[-500:]) < 1e-9) and -1e-3 - 1e-9 <= xr[-1] <= 1e-3 + 1e-9
        assert abs(tr["e"][-1]) < 5e-6
    finally:
        assert srv.stop() == 0
    ev = [e for e in srv.events() if e.get("event") == "control_lost"]
    assert ev and ev[-1]["client"] == "alice" and ev[-1]["stop"] is True


def test_a_key_revoked_on_sighup_loses_commands_and_telemetry_the_loop_runs_on(tmp_path):
    srv, keys = keyed_server(tmp_path, lease_s=5.0)
    try:
        with Client(srv.command, srv.telemetry, timeout_s=3, keys=keys.client("bob")) as bob, \
                Client(srv.command, srv.telemetry, timeout_s=10, keys=keys.client("alice")) as alice:
            assert bob.acquire()["holder"] == "bob"
            assert bob.wait_subscribed(10)
            t0 = alice.status()["ticks_run"]
            keys.write_allow(revoked=("rev", "bob"))
            srv.proc.send_signal(signal.SIGHUP)            # the launcher forwards it to the front-end
            ev = None
            end = time.monotonic() + 20
            while ev is None and time.monotonic() < end:
                ev = srv.find("keys_reloaded")
                time.sleep(0.1)
            assert ev is not None and ev["removed"] == ["bob"]
            with pytest.raises(ServiceTimeout):
                bob.status()                               # disconnected, and refused at the handshake again
            # bob's subscription is cut: drain what was queued, then nothing more
            while bob.sub.poll(200):
                bob.sub.recv_multipart()
            assert not bob.sub.poll(1500)
            # alice reconnects by herself (zmq) and is served; the loop never stopped; bob lost control
            st = None
            end = time.monotonic() + 20
            while st is None and time.monotonic() < end:
                try:
                    st = alice.status()
                except ServiceTimeout:
                    pass
            assert st is not None and st["ticks_run"] > t0 and st["control"]["held"] is False
            assert alice.acquire()["holder"] == "alice"
    finally:
        assert srv.stop() == 0


def test_the_fuzz_through_an_authenticated_connection(tmp_path):
    srv, keys = keyed_server(tmp_path, lease_s=30.0, rate_hz=1e6)
    rng = random.Random(12)
    n = 20_000
    try:
        with Client(srv.command, srv.telemetry, timeout_s=10, keys=keys.client("alice")) as alice, alice.control():
            alice.enable()
            time.sleep(1.5)                                  # settled at rest
            st0 = alice.status()
            sock = alice.sock
            codes: dict[str, int] = {}
            sent = 0
            window = 50
            inflight = 0
            while sent < n or inflight:
                while sent < n and inflight < window:
                    raw = fuzz_request(rng)
                    if is_valid(raw):
                        continue
                    sock.send(raw)
                    sent += 1
                    inflight += 1
                assert sock.poll(10000), "a fuzzed request was not answered"
                rep = P.unpack(sock.recv())
                inflight -= 1
                assert rep["ok"] is False, rep
                code = rep["error"]["code"]
                assert code in P.ERROR_CODES and code not in (P.INTERNAL, P.BUSY, P.FORBIDDEN, P.LOCKED), rep
                codes[code] = codes.get(code, 0) + 1
            time.sleep(0.5)
            st1 = alice.status()
        assert sum(codes.values()) == n and set(codes) >= {P.BAD_REQUEST, P.UNKNOWN_COMMAND, P.BAD_ARGUMENT}
        assert st1["state"] == "active" and st1["fault"] == "none" and st1["xr"] == st0["xr"]
        assert abs(st1["x"] - st0["x"]) < 20e-9          # one tick's sample (1 nm noise), not a mean
        print(f"\n{n} fuzzed requests over CURVE: {codes}")
    finally:
        assert srv.stop() == 0


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to become another user")
def test_another_local_user_cannot_open_the_core_channel(tmp_path):
    srv = Server(tmp_path)
    try:
        rdir = Path(srv.find("core_started")["runtime_dir"])
        assert stat.S_IMODE(rdir.stat().st_mode) == 0o700
        for name in ("core-in", "core-out"):
            assert stat.S_IMODE((rdir / name).stat().st_mode) == 0o600
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:                                          # the child: user nobody
            os.close(r)
            code = b"?"
            try:
                os.setgid(65534)
                os.setuid(65534)
                s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                try:
                    s.connect(str(rdir / "core-in"))
                    code = b"connected"
                except PermissionError:
                    code = b"denied"
                except OSError as exc:
                    code = f"oserror {exc.errno}".encode()
            finally:
                os.write(w, code)
                os._exit(0)
        os.close(w)
        os.waitpid(pid, 0)
        assert os.read(r, 64) == b"denied"
        os.close(r)
    finally:
        assert srv.stop() == 0


def _documented_status_fields() -> set[str]:
    """The field names of the status map table in docs/protocol.md."""
    text = (ROOT / "docs" / "protocol.md").read_text()
    table = text.split("### Status map", 1)[1].split("\n## ", 1)[0]
    out: set[str] = set()
    for line in table.splitlines():
        if line.startswith("| `"):
            out |= set(re.findall(r"`([a-z_]+)`", line.split("|")[1]))
    return out


def test_a_local_observer_without_keys_sees_only_what_the_protocol_documents(tmp_path):
    sim_config(tmp_path)
    cfg = tmp_path / "sim.toml"
    cfg.write_text(cfg.read_text().replace("[log]\n", '[auth]\nlocal_role = "observer"\n\n[log]\n', 1))
    srv = Server(tmp_path)
    try:
        with Client(srv.command, srv.telemetry, timeout_s=10) as c:
            st = c.status()
            assert st["client"] == {"name": "local", "role": "observer"}
            assert set(st) <= _documented_status_fields(), set(st) - _documented_status_fields()
            assert "pid" not in st["frontend"] and "holder" not in st["control"]
            for cmd in ("enable", "acquire", "reset"):
                with pytest.raises(ServiceError) as e:
                    c.request(cmd)
                assert e.value.code == P.FORBIDDEN
            c.estop()                                           # estop: from everyone
            assert c.status()["fault"] == "estop"
    finally:
        assert srv.stop() == 0
