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
