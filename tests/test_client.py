"""The client's decoding and gap detection without a server (the end-to-end use is in
test_service_subprocess.py), and its timeout when nobody answers."""

from __future__ import annotations

import numpy as np
import pytest

from controller.service.client import Batch, Client, Message, ServiceTimeout, concat
from controller.service import protocol as P


def tlm(seq, k0, n=25):
    arrays = {name: np.zeros(n, dtype=dt) for name, dt in P.TLM_DTYPES.items()}
    arrays["k"][:] = np.arange(k0, k0 + n)
    arrays["x"][:] = np.arange(k0, k0 + n) * 1e-9
    return [b"tlm", P.encode_tlm(seq, k0, n, 400e-6, arrays, 0)]


def test_gap_detection_per_topic_and_numpy_arrays():
    c = Client("tcp://127.0.0.1:1", "tcp://127.0.0.1:2", timeout_s=0.2)
    try:
        got = [c._decode(tlm(s, 25 * s)) for s in (4, 5, 8, 9)]
        assert [b.gap for b in got] == [0, 0, 2, 0]       # seq 6 and 7 were lost
        assert all(isinstance(b, Batch) and b.x.dtype == np.float64 and b.k[0] == b.k0 for b in got)
        ev = c._decode([b"evt", P.pack({"v": 1, "seq": 0, "kind": "state"})])
        ev2 = c._decode([b"evt", P.pack({"v": 1, "seq": 3, "kind": "fault"})])
        assert isinstance(ev, Message) and ev.gap == 0 and ev2.gap == 2      # evt counts its own seq
        tr = concat(got)
        assert np.array_equal(tr["k"], np.concatenate([np.arange(25 * s, 25 * s + 25) for s in (4, 5, 8, 9)]))
    finally:
        c.close()


def test_no_server_times_out():
    c = Client("tcp://127.0.0.1:1", "tcp://127.0.0.1:2", timeout_s=0.2)
    try:
        with pytest.raises(ServiceTimeout):
            c.status()
    finally:
        c.close()


def tlm_at(seq, k0, n=25, dt=400e-6):
    arrays = {name: np.zeros(n, dtype=d) for name, d in P.TLM_DTYPES.items()}
    arrays["k"][:] = np.arange(k0, k0 + n)
    arrays["t"][:] = arrays["k"] * dt
    arrays["x"][:] = arrays["k"] * 1e-9
    return [b"tlm", P.encode_tlm(seq, k0, n, dt, arrays, 0)]


@pytest.fixture
def publisher():
    """A PUB socket standing for the service's telemetry endpoint."""
    import zmq
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.setsockopt(zmq.LINGER, 0)
    port = pub.bind_to_random_port("tcp://127.0.0.1")
    yield pub, f"tcp://127.0.0.1:{port}"
    pub.close(0)
    ctx.term()


def test_trace_cuts_the_loop_clock_window_drops_old_batches_and_counts_lost_ones(publisher):
    pub, endpoint = publisher
    c = Client("tcp://127.0.0.1:1", endpoint, timeout_s=0.2)
    try:
        c.open_subscription(("tlm",))
        for _ in range(200):                               # until the subscription is live
            pub.send_multipart(tlm_at(0, 0))
            if c.sub.poll(20):
                break
        while c.sub.poll(50):                              # (the probes: not part of this test)
            c.sub.recv_multipart()
        # batches of 25 ticks (10 ms): 0-3 are old (queued before the command), 7 and 8 lost
        for seq in [0, 1, 2, 3, 4, 5, 6, 9, 10, 11, 12]:
            pub.send_multipart(tlm_at(seq, 25 * seq))
        t_from, t_to = 4 * 25 * 400e-6 + 0.002, 11 * 25 * 400e-6     # 42 ms .. 110 ms
        tr, lost = c.trace(t_from, t_to, timeout_s=5.0)
        assert tr["t"][0] >= t_from and tr["t"][0] - t_from < 400e-6     # starts at t_from ...
        assert tr["t"][-1] == pytest.approx(t_to)                         # ... ends at t_to
        assert lost == 2                                                  # seq 7, 8: a gap in k
        assert np.count_nonzero(np.diff(tr["k"]) > 1) == 1
        with pytest.raises(ServiceTimeout, match="t = 9.0000 s"):
            c.trace(0.0, 9.0, timeout_s=0.3)                             # never reached
    finally:
        c.close()


def test_subscribe_adds_topics_to_an_open_subscription(publisher):
    pub, endpoint = publisher
    c = Client("tcp://127.0.0.1:1", endpoint, timeout_s=0.2)
    try:
        c.open_subscription(("tlm",))                      # as wait_subscribed does
        got = None
        for j in range(200):                               # evt subscribed later must still arrive
            pub.send_multipart(tlm_at(j, 25 * j))
            pub.send_multipart([b"evt", P.pack({"v": 1, "seq": j, "kind": "fault"})])
            got = next((m for m in c.subscribe(("evt",), timeout_s=0.02) if isinstance(m, Message)), None)
            if got is not None:
                break
        assert isinstance(got, Message) and got.topic == "evt" and got.data["kind"] == "fault"
    finally:
        c.close()
