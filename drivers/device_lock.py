"""One process at a time on a device: an advisory lock (flock) per amplifier node and
per interferometer port, held from `configure` to `close` by whoever drives it (the
service's core, `nctf design`, `nctf drive`). A second one is refused before it sends
a byte: without the lock a second `nctf serve` ran the drive's start-up (NMT, SDO)
under the first one's loop and took its interferometer link, and `nctf drive reset`
sent NMT pre-operational to a drive the service was driving (both found by a review).

The kernel drops the lock when the process ends, however it ends (SIGKILL too), so no
stale lock outlives its holder. Files in $NCTF_LOCK_DIR (default <tmp>/nctf-locks),
never removed (removing a lock file while another process waits on it breaks flock);
each names its holder (pid and command line) for the refusal."""

from __future__ import annotations

import fcntl
import os
import re
import sys
import tempfile
from pathlib import Path

from hal.errors import HalError

LOCK_DIR_ENV = "NCTF_LOCK_DIR"


def lock_dir() -> Path:
    d = Path(os.environ.get(LOCK_DIR_ENV) or Path(tempfile.gettempdir()) / "nctf-locks")
    if not d.is_dir():
        d.mkdir(parents=True, exist_ok=True)
        try:
            os.chmod(d, 0o1777)          # shared by the users of the stage PC, like /tmp
        except OSError:
            pass
    return d


class DeviceLock:
    """`DeviceLock("amplifier socketcand 127.0.0.1:29536 can0 node 1", device=...)`;
    `acquire()` raises HalError naming the holder; `release()` is idempotent."""

    def __init__(self, what: str, device: str = "") -> None:
        self.what = what
        self.device = device
        self.path = lock_dir() / (re.sub(r"[^A-Za-z0-9_.-]+", "_", what).strip("_") + ".lock")
        self.fd = -1

    def acquire(self) -> None:
        if self.fd >= 0:
            return
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise HalError(f"{self.what} is in use by {holder}; one nctf process per device (a service, "
                           f"nctf design or nctf drive): stop that one first (lock {self.path})",
                           code="busy", device=self.device) from None
        except OSError:
            os.close(fd)
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} ({' '.join(sys.argv)[:300]})".encode(), 0)
        self.fd = fd

    def release(self) -> None:
        if self.fd >= 0:
            fd, self.fd = self.fd, -1
            try:
                os.ftruncate(fd, 0)
            except OSError:
                pass
            os.close(fd)                  # closing the descriptor releases the flock

    def __enter__(self) -> "DeviceLock":
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


class NoLock(DeviceLock):
    """python-can's `virtual` bus lives inside one process: nothing to share."""

    def acquire(self) -> None:
        pass


def amplifier_lock(cfg, device: str = "") -> DeviceLock:
    """The drive: its bus and node id (drivers.config.AmplifierConfig)."""
    bus = f"{cfg.host}:{cfg.port} {cfg.channel}" if cfg.interface == "socketcand" else cfg.channel
    cls = NoLock if cfg.interface == "virtual" else DeviceLock
    return cls(f"amplifier {cfg.interface} {bus} node {cfg.node_id}", device)


def interferometer_lock(cfg, device: str = "") -> DeviceLock:
    """The interferometer board: its port (a device path through its symlinks, or a URL)."""
    port = cfg.port
    if "://" not in port:
        port = os.path.realpath(port)
    return DeviceLock(f"interferometer {port}", device)
