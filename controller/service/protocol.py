"""The wire protocol of the service (docs/protocol.md):
request decoding and strict validation, the error codes, msgpack replies, and the
telemetry batch encoding/decoding. Pure functions, no sockets: the service, the
client and the tests share them.

A request that fails here raises ProtocolError(code, message) and changes nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import msgpack
import numpy as np

from controller.laws.base import LAW_NAMES  # noqa: F401  (protocol.LAW_NAMES: the one list)
from controller.loop.recorder import CHANNELS
from hal.errors import NctfError

VERSION = 1

BAD_REQUEST = "bad_request"
UNKNOWN_COMMAND = "unknown_command"
BAD_ARGUMENT = "bad_argument"
OUT_OF_RANGE = "out_of_range"
WRONG_STATE = "wrong_state"
INTERNAL = "internal"
BUSY = "busy"          # a rate, connection or queue limit of the front-end: retry later
FORBIDDEN = "forbidden"  # the client's role does not allow the command (controller.service.auth)
LOCKED = "locked"      # the command needs control, and this client does not hold it
ERROR_CODES = (BAD_REQUEST, UNKNOWN_COMMAND, BAD_ARGUMENT, OUT_OF_RANGE, WRONG_STATE, INTERNAL, BUSY,
               FORBIDDEN, LOCKED)

F = "float"      # a finite real number (msgpack int or float, not bool)
S = "str"
FL = "floats"    # finite reals: a list, or bytes of packed little-endian float64 (vectorised checks)
B = "bool"       # true / false

#: cmd -> {argument: (kind, required)}
COMMANDS: dict[str, dict[str, tuple[str, bool]]] = {
    "ping": {},
    "status": {},
    "enable": {},
    "disable": {},
    "estop": {},
    "reset": {},
    "hold": {},
    "stop": {},
    "acquire": {},
    "release": {},
    "step": {"target": (F, True)},
    "move": {"target": (F, True), "v_max": (F, True), "a_max": (F, True)},
    "sine": {"amplitude": (F, True), "frequency": (F, True), "cycles": (F, False), "offset": (F, False)},
    "trajectory": {"dt": (F, True), "points": (FL, True)},
    "controller": {"name": (S, True), "feedforward": (B, False)},
}

TOPIC_TLM = b"tlm"
TOPIC_EVT = b"evt"
TOPIC_STA = b"sta"


class ProtocolError(NctfError):
    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


@dataclass(frozen=True)
class Ranges:
    """What out_of_range is judged against (from the deployment config)."""
    soft_travel_m: float = 20e-3
    period_s: float = 400e-6
    v_max_m_per_s: float = 0.1
    a_max_m_per_s2: float = 5.0
    sine_amplitude_m: float = 10e-3
    sine_frequency_hz: float = 50.0
    sine_cycles_max: float = 1e6
    trajectory_points_max: int = 100_000
    trajectory_dt_max_s: float = 1.0


@dataclass
class Request:
    cmd: str
    id: Any = None
    args: dict[str, Any] = field(default_factory=dict)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def decode_request(raw: bytes, max_bytes: int) -> dict[str, Any]:
    """bytes -> the request map; bad_request if too large, not msgpack or not a map."""
    if len(raw) > max_bytes:
        raise ProtocolError(BAD_REQUEST, f"request of {len(raw)} bytes is larger than {max_bytes}")
    try:
        obj = msgpack.unpackb(raw, raw=False, strict_map_key=False, use_list=True)
    except Exception as exc:  # noqa: BLE001 - any decoder failure is the client's
        raise ProtocolError(BAD_REQUEST, f"not msgpack: {type(exc).__name__}") from None
    if not isinstance(obj, dict):
        raise ProtocolError(BAD_REQUEST, f"request must be a map, got {type(obj).__name__}")
    return obj


def request_id(obj: Any) -> Any:
    """The id to echo: an int or a short str, else None."""
    if isinstance(obj, dict):
        rid = obj.get("id")
        if (isinstance(rid, int) and not isinstance(rid, bool)) or (isinstance(rid, str) and len(rid) <= 256):
            return rid
    return None


#: a request this small is decoded for its id even when it is refused before decoding
#: (busy, forbidden), so that the client can match the refusal; larger ones get id null
PEEK_ID_MAX_BYTES = 4096


def _peek(raw: bytes) -> Any:
    """A small request decoded before validation (None if large or not msgpack; never raises)."""
    if len(raw) > PEEK_ID_MAX_BYTES:
        return None
    try:
        return msgpack.unpackb(raw, raw=False, strict_map_key=False)
    except Exception:  # noqa: BLE001 - any bytes at all
        return None


def peek_id(raw: bytes) -> Any:
    """The id of a small request, for a refusal sent before validation; None if the
    request is large or no map with a valid id (never raises)."""
    return request_id(_peek(raw))


def is_estop(raw: bytes) -> bool:
    """A small request whose cmd is "estop" (never raises): the front-end lets it past
    every load limit (clients, rate, queue), which exist to protect the service, not to
    keep a stop out."""
    obj = _peek(raw)
    return isinstance(obj, dict) and obj.get("cmd") == "estop"


def _finite(name: str, v: Any) -> float:
    if not _is_number(v):
        raise ProtocolError(BAD_ARGUMENT, f"{name!r} must be a number, got {type(v).__name__}")
    x = float(v)
    if not math.isfinite(x):
        raise ProtocolError(BAD_ARGUMENT, f"{name!r} must be finite, got {x!r}")
    return x


def _floats(name: str, v: Any, n_max: int) -> np.ndarray:
    """A list of numbers or packed little-endian float64 -> a float64 array, checked
    with vectorised operations (a 100,000-point trajectory costs ~ms, not ~100 ms)."""
    if isinstance(v, bytes):
        if len(v) % 8:
            raise ProtocolError(BAD_ARGUMENT, f"{name!r} as bytes must be packed float64 (length {len(v)} "
                                              f"is not a multiple of 8)")
        n = len(v) // 8
        if n > n_max:
            raise ProtocolError(OUT_OF_RANGE, f"{name!r} has {n} points, at most {n_max}")
        p = np.frombuffer(v, dtype="<f8")
    elif isinstance(v, list):
        if len(v) > n_max:
            raise ProtocolError(OUT_OF_RANGE, f"{name!r} has {len(v)} points, at most {n_max}")
        for j, x in enumerate(v):
            if type(x) is not float and type(x) is not int:     # bool, str, None, nested list
                raise ProtocolError(BAD_ARGUMENT, f"'{name}[{j}]' must be a number, got {type(x).__name__}")
        try:
            p = np.array(v, dtype="<f8")
        except OverflowError:
            big = next(j for j, x in enumerate(v) if abs(x) > 1e308)
            raise ProtocolError(BAD_ARGUMENT, f"'{name}[{big}]' must be finite, got a huge integer") from None
    else:
        raise ProtocolError(BAD_ARGUMENT, f"{name!r} must be a list of numbers or packed float64 bytes, "
                                          f"got {type(v).__name__}")
    bad = np.flatnonzero(~np.isfinite(p))
    if bad.size:
        j = int(bad[0])
        raise ProtocolError(BAD_ARGUMENT, f"'{name}[{j}]' must be finite, got {float(p[j])!r}")
    return p


#: the slowest move accepted: 1 nm/s and 1 nm/s^2 (a finite duration, a non-zero peak
#: speed for any distance of a count or more)
MOVE_V_MIN_M_PER_S = 1e-9
MOVE_A_MIN_M_PER_S2 = 1e-9


def _check_range(name: str, x: float, lo: float, hi: float, unit: str, lo_open: bool = False) -> None:
    if (x <= lo if lo_open else x < lo) or x > hi:
        lb = "(" if lo_open else "["
        u = f" {unit}" if unit else ""
        raise ProtocolError(OUT_OF_RANGE, f"{name!r} = {x!r}{u} outside {lb}{lo:g}, {hi:g}]{u}")


def validate(obj: dict[str, Any], r: Ranges) -> Request:
    """Check one decoded request strictly; returns it normalised (floats are floats)."""
    if "cmd" not in obj:
        raise ProtocolError(BAD_REQUEST, "no 'cmd' in request")
    cmd = obj["cmd"]
    if not isinstance(cmd, str):
        raise ProtocolError(BAD_REQUEST, f"'cmd' must be a string, got {type(cmd).__name__}")
    if cmd not in COMMANDS:
        raise ProtocolError(UNKNOWN_COMMAND, f"unknown command {cmd[:64]!r}; known: {', '.join(COMMANDS)}")
    rid = obj.get("id")
    if rid is not None and request_id(obj) is None:
        raise ProtocolError(BAD_ARGUMENT, "'id' must be an integer or a string of at most 256 characters")
    spec = COMMANDS[cmd]
    extra = [k for k in obj if k not in spec and k not in ("cmd", "id")]
    if extra:
        raise ProtocolError(BAD_ARGUMENT, f"unexpected argument {str(extra[0])[:64]!r} for {cmd!r}; "
                                          f"arguments: {', '.join(spec) or 'none'}")
    args: dict[str, Any] = {}
    for name, (kind, required) in spec.items():
        if name not in obj:
            if required:
                raise ProtocolError(BAD_ARGUMENT, f"{cmd!r} needs argument {name!r}")
            continue
        v = obj[name]
        if kind == F:
            args[name] = _finite(name, v)
        elif kind == B:
            if not isinstance(v, bool):
                raise ProtocolError(BAD_ARGUMENT, f"{name!r} must be true or false, got {type(v).__name__}")
            args[name] = v
        elif kind == S:
            if not isinstance(v, str):
                raise ProtocolError(BAD_ARGUMENT, f"{name!r} must be a string, got {type(v).__name__}")
            args[name] = v
        else:
            args[name] = _floats(name, v, r.trajectory_points_max)
    _check_ranges(cmd, args, r)
    return Request(cmd=cmd, id=rid, args=args)


def need_active(cmd: str, state: str) -> None:
    """wrong_state unless the service is active (motion commands)."""
    if state != "active":
        raise ProtocolError(WRONG_STATE, f"{cmd!r} needs state active, state is {state}"
                            + (" (reset, then enable)" if state == "fault" else " (enable first)"))


def validate_raw(raw: bytes, max_bytes: int, r: Ranges, state: str,
                 gate: Callable[[str], None] | None = None) -> tuple[Any, Request]:
    """bytes -> (id, validated Request), or ProtocolError (with `.rid`, the id to echo,
    and `.cmd`, the command name for a log line: at most 32 characters, "?" if none).
    The cheap checks come before the arguments are looked at (a refused 100,000-point
    upload must not cost its validation): `gate(cmd)` (the front-end's role and control
    check, raising ProtocolError) for a known command, then the state of a trajectory."""
    obj = decode_request(raw, max_bytes)
    rid = request_id(obj)
    try:
        cmd = obj.get("cmd")
        if gate is not None and isinstance(cmd, str) and cmd in COMMANDS:
            gate(cmd)
        if cmd == "trajectory":
            need_active("trajectory", state)
        return rid, validate(obj, r)
    except ProtocolError as exc:
        exc.rid = rid
        exc.cmd = cmd[:32] if isinstance(cmd, str) else "?"
        raise


def _check_ranges(cmd: str, a: dict[str, Any], r: Ranges) -> None:
    s = r.soft_travel_m
    if cmd in ("step", "move"):
        _check_range("target", a["target"], -s, s, "m")
    if cmd == "move":
        # lower limits: a denormal a_max made dist * a underflow to a zero-duration move
        # (a step in disguise), and a tiny v_max an infinite one
        _check_range("v_max", a["v_max"], MOVE_V_MIN_M_PER_S, r.v_max_m_per_s, "m/s")
        _check_range("a_max", a["a_max"], MOVE_A_MIN_M_PER_S2, r.a_max_m_per_s2, "m/s^2")
    elif cmd == "sine":
        amp, f = a["amplitude"], a["frequency"]
        _check_range("amplitude", amp, 0.0, r.sine_amplitude_m, "m", lo_open=True)
        _check_range("frequency", f, 0.0, r.sine_frequency_hz, "Hz", lo_open=True)
        if "cycles" in a:
            _check_range("cycles", a["cycles"], 0.0, r.sine_cycles_max, "")
        off = a.get("offset", 0.0)
        _check_range("offset", off, -s, s, "m")
        if abs(off) + amp > s:
            raise ProtocolError(OUT_OF_RANGE, f"offset {off!r} m +- amplitude {amp!r} m leaves the soft travel +-{s} m")
        w = 2.0 * math.pi * f
        if amp * w > r.v_max_m_per_s:
            raise ProtocolError(OUT_OF_RANGE, f"peak velocity {amp * w:.4g} m/s above {r.v_max_m_per_s} m/s")
        if amp * w * w > r.a_max_m_per_s2:
            raise ProtocolError(OUT_OF_RANGE, f"peak acceleration {amp * w * w:.4g} m/s^2 above {r.a_max_m_per_s2} m/s^2")
    elif cmd == "trajectory":
        dt = a["dt"]
        _check_range("dt", dt, r.period_s, r.trajectory_dt_max_s, "s")
        pts = a["points"]
        if len(pts) < 2:
            raise ProtocolError(OUT_OF_RANGE, "'points' needs at least 2 points")
        p = pts
        bad = np.flatnonzero(np.abs(p) > s)
        if bad.size:
            j = int(bad[0])
            raise ProtocolError(OUT_OF_RANGE, f"points[{j}] = {float(p[j])!r} m outside the soft travel +-{s} m")
        v = float(np.max(np.abs(np.diff(p)))) / dt
        if v > r.v_max_m_per_s:
            raise ProtocolError(OUT_OF_RANGE, f"velocity between points {v:.4g} m/s above {r.v_max_m_per_s} m/s")
    elif cmd == "controller":
        if a["name"] not in LAW_NAMES:
            raise ProtocolError(BAD_ARGUMENT, f"unknown controller {a['name'][:64]!r}; known: {', '.join(LAW_NAMES)}")


# -- replies ------------------------------------------------------------------------
def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def unpack(raw: bytes) -> Any:
    return msgpack.unpackb(raw, raw=False, strict_map_key=False)


def ok_reply(rid: Any, result: dict[str, Any] | None = None) -> dict[str, Any]:
    return {"id": rid, "ok": True, "result": result or {}}


def error_reply(rid: Any, code: str, message: str) -> dict[str, Any]:
    return {"id": rid, "ok": False, "error": {"code": code, "message": message}}


# -- telemetry ------------------------------------------------------------------------
#: channels of a tlm batch, in order: name -> dtype (little-endian)
TLM_DTYPES: dict[str, str] = {name: dtype for name, (dtype, _) in CHANNELS.items()}


def encode_tlm(seq: int, k0: int, n: int, dt_s: float, arrays: dict[str, np.ndarray], start: int) -> bytes:
    """One batch: ticks start..start+n-1 of the (contiguous) ring arrays."""
    msg: dict[str, Any] = {"v": VERSION, "seq": seq, "k0": k0, "n": n, "dt": dt_s, "dtypes": TLM_DTYPES}
    end = start + n
    for name in TLM_DTYPES:
        msg[name] = arrays[name][start:end].tobytes()
    return msgpack.packb(msg, use_bin_type=True)


def decode_tlm(payload: bytes) -> dict[str, Any]:
    """A tlm payload -> {"seq", "k0", "n", "dt", and each channel as a numpy array}."""
    m = unpack(payload)
    out: dict[str, Any] = {k: m[k] for k in ("v", "seq", "k0", "n", "dt")}
    for name, dt in m["dtypes"].items():
        out[name] = np.frombuffer(m[name], dtype=dt)
    return out
