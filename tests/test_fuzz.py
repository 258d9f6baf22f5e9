"""Issue 11: bad input never reaches the stage. 20,000 fuzzed requests (random bytes,
broken msgpack, wrong shapes, NaN/inf, huge values, unknown keys) against the service
while it holds position on the virtual clock: every one gets a reply with a documented
error code, none is `internal`, and the stage does not move. Plus a property test of
the front-end's decoder and validator: any bytes give a ProtocolError with a
documented code or a valid request."""

from __future__ import annotations

import math
import random

import msgpack
import numpy as np
from hypothesis import given, settings, strategies as st

from controller.service import protocol as P

try:
    from tests.service_fixtures import Harness
except ImportError:  # pragma: no cover
    from service_fixtures import Harness

RANGES = P.Ranges()
ODD_VALUES = [float("nan"), float("inf"), -float("inf"), 1e308, -1e308, 2**63, -2**63, 0, -1, 1e-320,
              True, False, None, "", "x" * 300, b"\x00" * 9, [], {}, [1, "a"], {"a": 1}, 3.5, -22e-3, 1.0]


def fuzz_request(rng: random.Random) -> bytes:
    kind = rng.randrange(6)
    if kind == 0:                                        # random bytes
        return bytes(rng.randrange(256) for _ in range(rng.randrange(0, 64)))
    if kind == 1:                                        # broken msgpack: a valid request cut short or flipped
        raw = bytearray(msgpack.packb({"cmd": rng.choice(list(P.COMMANDS)), "target": 1e-3, "id": 5}))
        if rng.random() < 0.5 and len(raw) > 1:
            return bytes(raw[: rng.randrange(1, len(raw))])
        raw[rng.randrange(len(raw))] ^= 1 << rng.randrange(8)
        return bytes(raw)
    if kind == 2:                                        # the wrong shape
        return msgpack.packb(rng.choice([[1, 2], "step", 3, None, [{"cmd": "step"}], {1: 2}]))
    # a map with a known or unknown command and bad, odd or extra arguments
    cmd = rng.choice(list(P.COMMANDS) + ["fly", "", "STEP", "enable "])
    obj = {"cmd": cmd}
    if rng.random() < 0.3:
        obj["id"] = rng.choice(ODD_VALUES)
    spec = P.COMMANDS.get(cmd, {})
    for name in spec:
        if rng.random() < 0.8:
            obj[name] = rng.choice(ODD_VALUES)
    if rng.random() < 0.3:
        obj[rng.choice(["j_max", "speed", "points", "x"])] = rng.choice(ODD_VALUES)
    return msgpack.packb(obj, use_bin_type=True)


def is_valid(raw: bytes) -> bool:
    try:
        P.validate_raw(raw, 1 << 20, RANGES, "active")
    except P.ProtocolError:
        return False
    return True


def test_twenty_thousand_fuzzed_requests_while_holding():
    rng = random.Random(11)
    h = Harness(loop={"feedforward": False})
    h.ticks(10)
    assert h.cmd("enable")["ok"]
    h.ticks(2500)                                        # settled at rest
    before = h.trace()["x"][-500:].mean()
    xr0 = h.svc.loop.xr_m
    codes: dict[str, int] = {}
    sent = 0
    while sent < 20_000:
        raw = fuzz_request(rng)
        if is_valid(raw):                                # a valid command (e.g. `disable`) is not bad input
            continue
        rep = h.raw(raw)
        assert rep["ok"] is False, (raw, rep)
        code = rep["error"]["code"]
        assert code in P.ERROR_CODES and code != P.INTERNAL, (raw, rep)
        assert isinstance(rep["error"]["message"], str) and rep["error"]["message"]
        codes[code] = codes.get(code, 0) + 1
        sent += 1
        if sent % 4 == 0:
            h.ticks(1)                                   # commands_per_tick = 4: the loop runs on meanwhile
    h.ticks(500)
    after = h.trace()["x"][-500:].mean()
    st_ = h.cmd("status")["result"]
    assert st_["state"] == "active" and h.svc.loop.xr_m == xr0
    assert abs(after - before) < 2e-9, (before, after)
    assert set(codes) >= {P.BAD_REQUEST, P.UNKNOWN_COMMAND, P.BAD_ARGUMENT}, codes
    print(f"\n20,000 fuzzed requests: {codes}; held position moved {abs(after - before) * 1e9:.2f} nm")


@settings(max_examples=2000, deadline=None)
@given(st.binary(max_size=256))
def test_any_bytes_give_a_documented_code_or_a_valid_request(raw):
    for state in ("active", "inactive", "fault"):
        try:
            rid, req = P.validate_raw(raw, 1 << 20, RANGES, state)
        except P.ProtocolError as exc:
            assert exc.code in P.ERROR_CODES and exc.code not in (P.INTERNAL, P.BUSY)
            continue
        assert req.cmd in P.COMMANDS
        for v in req.args.values():
            if isinstance(v, float):
                assert math.isfinite(v)
            elif isinstance(v, np.ndarray):
                assert np.all(np.isfinite(v))


json_like = st.recursive(st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats() | st.text(max_size=8)
                         | st.binary(max_size=16),
                         lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
                         max_leaves=12)


@settings(max_examples=2000, deadline=None)
@given(st.sampled_from(list(P.COMMANDS)), st.dictionaries(st.sampled_from(["target", "v_max", "a_max", "amplitude",
                                                                           "frequency", "cycles", "offset", "dt",
                                                                           "points", "name", "feedforward", "id"]),
                                                          json_like, max_size=6))
def test_any_map_gives_a_documented_code_or_a_valid_request(cmd, args):
    raw = msgpack.packb({"cmd": cmd, **args}, use_bin_type=True)
    try:
        P.validate_raw(raw, 1 << 20, RANGES, "active")
    except P.ProtocolError as exc:
        assert exc.code in P.ERROR_CODES and exc.code not in (P.INTERNAL, P.BUSY)
