"""Request validation (docs/protocol.md): every error code from the pure validator,
and a hypothesis property test that throws random requests at it."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from controller.service import protocol as P

R = P.Ranges()


def check(obj, max_bytes=1 << 20):
    raw = obj if isinstance(obj, bytes) else msgpack.packb(obj, use_bin_type=True)
    return P.validate(P.decode_request(raw, max_bytes), R)


def code_of(obj, **kw):
    with pytest.raises(P.ProtocolError) as ei:
        check(obj, **kw)
    return ei.value.code


def test_valid_requests_are_normalised_to_floats():
    r = check({"cmd": "move", "id": 17, "target": 0, "v_max": 0.01, "a_max": 1})
    assert r.cmd == "move" and r.id == 17
    assert r.args == {"target": 0.0, "v_max": 0.01, "a_max": 1.0}
    assert all(type(v) is float for v in r.args.values())
    assert check({"cmd": "status"}).args == {}
    pts = check({"cmd": "trajectory", "dt": 1e-3, "points": [0, 1e-6, 2e-6]}).args["points"]
    assert pts.dtype == np.float64 and pts.tolist() == [0.0, 1e-6, 2e-6]
    packed = np.array([0.0, 1e-6, 2e-6], "<f8").tobytes()      # the same points packed (the client's form)
    assert check({"cmd": "trajectory", "dt": 1e-3, "points": packed}).args["points"].tolist() == [0.0, 1e-6, 2e-6]


@pytest.mark.parametrize("raw", [b"\xc1", b"", b"\x92\x01", b"\x81\xa3cmd"])
def test_not_msgpack_or_not_a_map_is_bad_request(raw):
    assert code_of(raw) == P.BAD_REQUEST


def test_too_large_no_cmd_and_non_string_cmd_are_bad_request():
    assert code_of({"cmd": "ping", "pad": "x" * 200}, max_bytes=100) == P.BAD_REQUEST
    assert code_of({"target": 1.0}) == P.BAD_REQUEST
    assert code_of({"cmd": 3}) == P.BAD_REQUEST
    assert code_of([1, 2]) == P.BAD_REQUEST


def test_unknown_command():
    assert code_of({"cmd": "jump", "target": 0.0}) == P.UNKNOWN_COMMAND


@pytest.mark.parametrize("obj", [
    {"cmd": "step"},                                          # missing
    {"cmd": "step", "target": 0.0, "speed": 1.0},             # extra
    {"cmd": "ping", "x": 1},                                  # extra on a no-argument command
    {"cmd": "step", "target": "1mm"},                         # wrong type
    {"cmd": "step", "target": True},                          # bool is not a number
    {"cmd": "step", "target": math.nan},                      # NaN
    {"cmd": "step", "target": math.inf},                      # infinite
    {"cmd": "sine", "amplitude": 1e-3, "frequency": -math.inf},
    {"cmd": "trajectory", "dt": 1e-3, "points": [0.0, math.nan]},
    {"cmd": "trajectory", "dt": 1e-3, "points": "0,1"},
    {"cmd": "controller", "name": 3},
    {"cmd": "controller", "name": "pid"},
    {"cmd": "status", "id": [1]},                             # id must be int or str
])
def test_bad_argument(obj):
    assert code_of(obj) == P.BAD_ARGUMENT


@pytest.mark.parametrize("obj", [
    {"cmd": "step", "target": 20.001e-3},                     # beyond soft travel (20 mm)
    {"cmd": "move", "target": -0.03, "v_max": 0.01, "a_max": 1.0},
    {"cmd": "move", "target": 0.0, "v_max": 0.0, "a_max": 1.0},   # v_max must be > 0
    {"cmd": "move", "target": 0.0, "v_max": 0.2, "a_max": 1.0},   # above 0.1 m/s
    {"cmd": "move", "target": 0.0, "v_max": 0.01, "a_max": 6.0},  # above 5 m/s^2
    {"cmd": "sine", "amplitude": 11e-3, "frequency": 0.1},
    {"cmd": "sine", "amplitude": 1e-3, "frequency": 60.0},
    {"cmd": "sine", "amplitude": 1e-3, "frequency": 0.5, "offset": 19.5e-3},  # leaves the travel
    {"cmd": "sine", "amplitude": 1e-3, "frequency": 40.0},    # 1e-3*(2 pi 40)^2 = 63 m/s^2 > 5
    {"cmd": "sine", "amplitude": 1e-3, "frequency": 1.0, "cycles": -1},
    {"cmd": "trajectory", "dt": 1e-4, "points": [0.0, 0.0]},  # dt below the loop period
    {"cmd": "trajectory", "dt": 1e-3, "points": [0.0]},
    {"cmd": "trajectory", "dt": 1e-3, "points": [0.0, 0.021]},
    {"cmd": "trajectory", "dt": 1e-3, "points": [0.0, 1e-3]},  # 1 m/s between points > 0.1
])
def test_out_of_range(obj):
    assert code_of(obj) == P.OUT_OF_RANGE


def test_sine_limits_by_hand():
    # 1 mm at 0.5 Hz: v = 2 pi 0.5 1e-3 = 3.14 mm/s, a = 9.87 mm/s^2: accepted
    assert check({"cmd": "sine", "amplitude": 1e-3, "frequency": 0.5}).args["frequency"] == 0.5
    # a_max 5 m/s^2 allows 1 mm up to f = sqrt(5/1e-3)/(2 pi) = 11.25 Hz
    check({"cmd": "sine", "amplitude": 1e-3, "frequency": 11.2})
    with pytest.raises(P.ProtocolError):
        check({"cmd": "sine", "amplitude": 1e-3, "frequency": 11.3})


def test_replies_and_ids_roundtrip():
    assert P.request_id({"id": "a"}) == "a" and P.request_id({"id": 3.5}) is None
    rep = P.unpack(P.pack(P.error_reply(7, P.OUT_OF_RANGE, "m")))
    assert rep == {"id": 7, "ok": False, "error": {"code": "out_of_range", "message": "m"}}


def test_tlm_batch_roundtrip_little_endian():
    arrays = {n: np.arange(50).astype(dt) * (1e-6 if dt == "<f8" else 1) for n, dt in P.TLM_DTYPES.items()}
    payload = P.encode_tlm(5, 1234, 25, 400e-6, arrays, 25)
    m = msgpack.unpackb(payload, raw=False)
    assert m["v"] == 1 and m["seq"] == 5 and m["k0"] == 1234 and m["n"] == 25
    assert len(m["x"]) == 25 * 8 and len(m["flags"]) == 25 * 4
    d = P.decode_tlm(payload)
    assert np.array_equal(d["k"], np.arange(25, 50))
    assert d["x"][0] == pytest.approx(25e-6)


# -- property test ------------------------------------------------------------------------
scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**63 - 1), st.floats(allow_nan=True),
                    st.text(max_size=8), st.binary(max_size=8))
values = st.recursive(scalars, lambda ch: st.lists(ch, max_size=4) | st.dictionaries(st.text(max_size=6), ch, max_size=4),
                      max_leaves=8)
names = st.sampled_from(list(P.COMMANDS) + ["", "jump", "STATUS"])
arg_names = st.sampled_from(["target", "v_max", "a_max", "j_max", "amplitude", "frequency", "cycles", "offset",
                             "dt", "points", "name", "id", "extra"])
requests = st.one_of(
    st.fixed_dictionaries({"cmd": names}, optional={}).flatmap(
        lambda base: st.dictionaries(arg_names, st.one_of(values, st.floats(-0.05, 0.05)), max_size=5).map(
            lambda d: {**d, **base})),
    values,
)


@given(requests)
@settings(max_examples=400, deadline=None)
def test_validator_only_fails_with_a_protocol_error(obj):
    raw = msgpack.packb(obj, use_bin_type=True)
    try:
        req = check(raw)
    except P.ProtocolError as exc:
        assert exc.code in P.ERROR_CODES and exc.code != P.INTERNAL
        return
    # what passes is a known command with exactly its arguments, all finite and in range
    spec = P.COMMANDS[req.cmd]
    assert set(req.args) <= set(spec)
    assert all(name in req.args for name, (_, required) in spec.items() if required)
    for name, v in req.args.items():
        if isinstance(v, float):
            assert math.isfinite(v)
    if "target" in req.args:
        assert abs(req.args["target"]) <= R.soft_travel_m


@given(st.binary(max_size=64))
@settings(max_examples=300, deadline=None)
def test_random_bytes_never_crash_the_decoder(raw):
    try:
        check(raw)
    except P.ProtocolError as exc:
        assert exc.code in P.ERROR_CODES
