"""The bounded channel between the real-time core and the front-end (docs/service.md,
"Two processes"): two ZeroMQ PUSH/PULL pairs over ipc in a private directory.

    front-end  --PUSH-->  core-in   (validated requests, heartbeats)
    front-end  <--PULL--  core-out  (replies, tlm batches, events, status, log lines)

The core binds both (it outlives a front-end; a restarted front-end connects again).
Every send from the core is NOBLOCK against a bounded high-water mark: a full queue
drops that message and counts it, it never waits. The core reads at most
`commands_per_tick` messages per tick. Both sides run ZeroMQ's I/O thread, which
holds no GIL, so the channel adds no Python thread to the core.

Messages are multipart: [kind, ...] with kind one of the K_* bytes below; bodies
are msgpack maps except tlm (the protocol's tlm payload, forwarded as is) and the
fid (the front-end's opaque id of the client request). A trajectory's points do not
travel here: they are in a shared-memory slot next to the sockets
(controller.service.slots), and the request names the slot.
"""

from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path
from typing import Any, Iterable

import msgpack
import zmq

from controller.service.slots import TrajectorySlots

K_REQ = b"req"     # front -> core: [K_REQ, fid, msgpack {cmd, id, args}]
K_HB = b"hb"       # front -> core: [K_HB]            (the front-end is alive)
K_REP = b"rep"     # core -> front: [K_REP, fid, msgpack reply, msgpack status]
K_TLM = b"tlm"     # core -> front: [K_TLM, payload]  (protocol tlm payload, seq set by the core)
K_EVT = b"evt"     # core -> front: [K_EVT, msgpack {kind, t, ...}]
K_STA = b"sta"     # core -> front: [K_STA, msgpack status]
K_LOG = b"log"     # core -> front: [K_LOG, one log line, msgpack (logs.CORE_PROCESSORS)]

#: room in the front-end -> core queue kept for estop beyond [zmq] pending_max: the
#: load limits never keep a stop out (controller.service.frontend.FrontEnd.handle)
ESTOP_RESERVE = 16

IN_NAME = "core-in"
OUT_NAME = "core-out"


OWNER_NAME = "owner"     # in a launcher's runtime directory: "pid starttime" of that launcher


def _start_time(pid: int) -> str:
    """The process's start time in clock ticks since boot (/proc/PID/stat field 22): with
    the pid it names one process, never a later one that reused the pid. "" if gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat_line = f.read().decode("ascii", "replace")
    except OSError:
        return ""
    return stat_line.rsplit(")", 1)[-1].split()[19]


def private_dir(base: str | None = None, owner: bool = False) -> Path:
    """A fresh directory only this user can enter (0700) for the ipc sockets and the
    trajectory slots: in $XDG_RUNTIME_DIR, else /dev/shm (both tmpfs: the slots are
    memory, never written back to a disk), else the temporary directory. `owner`: mark
    it as this process's (OWNER_NAME), so that remove_stale_dirs() can tell it is left
    over once this process is gone without removing it (killed with SIGKILL)."""
    root = base or os.environ.get("XDG_RUNTIME_DIR") or None
    if root is None and os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK | os.X_OK):
        root = "/dev/shm"
    d = Path(tempfile.mkdtemp(prefix="nctf-", dir=root))
    os.chmod(d, stat.S_IRWXU)
    if owner:
        pid = os.getpid()
        (d / OWNER_NAME).write_text(f"{pid} {_start_time(pid)}\n")
    return d


def remove_stale_dirs(root: str | Path) -> list[str]:
    """Remove this user's runtime directories in `root` whose owning launcher is gone
    (a `nctf serve` killed with SIGKILL leaves its sockets and trajectory slots, which
    are memory on /dev/shm). Directories without an owner mark (in-process services,
    benchmarks) and those of running launchers are left alone. Returns the removed paths."""
    import shutil
    removed = []
    uid = os.getuid()
    for d in Path(root).glob("nctf-*"):
        try:
            if not d.is_dir() or d.is_symlink() or d.stat().st_uid != uid:
                continue
            pid_s, _, start = (d / OWNER_NAME).read_text().strip().partition(" ")
            pid = int(pid_s)
        except (OSError, ValueError):
            continue
        if pid == os.getpid() or (_start_time(pid) == start and start):
            continue                                   # its launcher runs
        shutil.rmtree(d, ignore_errors=True)
        if not d.exists():
            removed.append(str(d))
    return removed


def endpoints(runtime_dir: str | Path) -> tuple[str, str]:
    d = Path(runtime_dir)
    return f"ipc://{d / IN_NAME}", f"ipc://{d / OUT_NAME}"


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


class CoreChannel:
    """The core's end. `recv()` never blocks; every `send_*` never blocks."""

    def __init__(self, runtime_dir: str | Path, out_hwm: int = 1000, in_hwm: int = 64,
                 io_cpus: Iterable[int] = (), trajectory_points_max: int = 0) -> None:
        """`io_cpus`: the CPUs zmq's I/O thread may run on (empty: any). The core passes
        every CPU but its own: the kernel here does not preempt (PREEMPT_NONE), so the
        I/O thread's work on the loop's CPU delays the loop's wake-up, whatever their
        priorities (docs/service.md). `trajectory_points_max` > 0: create the trajectory
        slots of that many points (`self.slots`)."""
        in_ep, out_ep = endpoints(runtime_dir)
        self.slots = TrajectorySlots.create(runtime_dir, trajectory_points_max) if trajectory_points_max > 0 else None
        self.ctx = zmq.Context(io_threads=1)
        for cpu in io_cpus:                               # before the first socket starts the thread
            self.ctx.set(zmq.THREAD_AFFINITY_CPU_ADD, int(cpu))
        self.pull = self.ctx.socket(zmq.PULL)
        self.pull.setsockopt(zmq.RCVHWM, in_hwm)
        self.pull.setsockopt(zmq.LINGER, 0)
        self.pull.bind(in_ep)
        self.push = self.ctx.socket(zmq.PUSH)
        self.push.setsockopt(zmq.SNDHWM, out_hwm)
        self.push.setsockopt(zmq.LINGER, 0)
        self.push.bind(out_ep)
        for ep in (in_ep, out_ep):                        # sockets: owner only
            os.chmod(ep[len("ipc://"):], stat.S_IRUSR | stat.S_IWUSR)
        self.dropped = {K_REP: 0, K_TLM: 0, K_EVT: 0, K_STA: 0, K_LOG: 0}
        self.sent = {K_REP: 0, K_TLM: 0, K_EVT: 0, K_STA: 0, K_LOG: 0}

    def readable(self) -> bool:
        return bool(self.pull.getsockopt(zmq.EVENTS) & zmq.POLLIN)

    def recv(self) -> list[bytes] | None:
        """One message (its frames), or None."""
        try:
            return self.pull.recv_multipart(zmq.NOBLOCK)
        except zmq.Again:
            return None

    def _send(self, kind: bytes, frames: tuple[bytes, ...]) -> bool:
        try:
            self.push.send_multipart((kind, *frames), zmq.NOBLOCK)
        except zmq.ZMQError:       # Again (full or no front-end), or the context is closing
            self.dropped[kind] += 1
            return False
        self.sent[kind] += 1
        return True

    def send_reply(self, fid: bytes, reply: dict[str, Any], status: dict[str, Any]) -> bool:
        return self._send(K_REP, (fid, _pack(reply), _pack(status)))

    def send_tlm(self, payload: bytes) -> bool:
        return self._send(K_TLM, (payload,))

    def send_event(self, msg: dict[str, Any]) -> bool:
        return self._send(K_EVT, (_pack(msg),))

    def send_status(self, status: dict[str, Any]) -> bool:
        return self._send(K_STA, (_pack(status),))

    def send_log(self, packed: bytes) -> bool:
        return self._send(K_LOG, (packed,))

    def close(self, linger_ms: int = 1000) -> None:
        """Close; what is queued gets `linger_ms` to reach the front-end."""
        self.push.setsockopt(zmq.LINGER, linger_ms)
        self.pull.close(0)
        self.push.close()
        self.ctx.term()
        if self.slots is not None:
            self.slots.close()


class FrontChannel:
    """The front-end's end: connects to a core's runtime directory."""

    def __init__(self, runtime_dir: str | Path, ctx: zmq.Context, in_hwm: int = 64) -> None:
        self.runtime_dir = Path(runtime_dir)
        self._slots: TrajectorySlots | None = None
        in_ep, out_ep = endpoints(runtime_dir)
        self.push = ctx.socket(zmq.PUSH)
        self.push.setsockopt(zmq.SNDHWM, in_hwm)       # requests in flight to the core, at most
        self.push.setsockopt(zmq.LINGER, 0)
        self.push.setsockopt(zmq.IMMEDIATE, 1)          # no queueing before the core is there
        self.push.connect(in_ep)
        self.pull = ctx.socket(zmq.PULL)
        self.pull.setsockopt(zmq.LINGER, 0)
        self.pull.connect(out_ep)

    def send_request(self, fid: bytes, body: dict[str, Any]) -> bool:
        """False when the core's queue is full (the caller answers busy)."""
        try:
            self.push.send_multipart((K_REQ, fid, _pack(body)), zmq.NOBLOCK)
        except zmq.Again:
            return False
        return True

    def slots(self) -> TrajectorySlots:
        """The core's trajectory slots, mapped at the first use (the core made them
        before it said `ready`). FileNotFoundError or slots.SlotError if not there."""
        if self._slots is None:
            self._slots = TrajectorySlots.open(self.runtime_dir)
        return self._slots

    def heartbeat(self) -> None:
        try:
            self.push.send(K_HB, zmq.NOBLOCK)
        except zmq.Again:
            pass

    def close(self) -> None:
        self.push.close(0)
        self.pull.close(0)
        if self._slots is not None:
            self._slots.close()


LAUNCHER_PID_ENV = "NCTF_LAUNCHER_PID"


def die_with_parent(sig: int = 15) -> None:
    """Linux: get `sig` (SIGTERM) when the launcher dies, even by SIGKILL, so that the
    core disables the amplifier and the front-end closes its ports (PR_SET_PDEATHSIG).
    A launcher that died before this call sends nothing: then the parent is no longer
    the launcher whose pid is in NCTF_LAUNCHER_PID, and this process exits at once
    (seen: a front-end restarted just as its launcher was killed lived on as an orphan)."""
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, sig, 0, 0, 0)        # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass
    want = os.environ.get(LAUNCHER_PID_ENV)
    if want and want.isdigit() and os.getppid() != int(want):
        raise SystemExit(1)

