"""Best-effort real-time set-up of a loop process (SCHED_FIFO, CPU affinity, mlockall,
gc.freeze + gc.disable), each step reported as applied or refused, never silently
assumed; and its undoing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
from typing import Any

MCL_CURRENT = 1
MCL_FUTURE = 2


def _mlockall() -> tuple[bool, str]:
    name = ctypes.util.find_library("c") or "libc.so.6"
    libc = ctypes.CDLL(name, use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        return False, f"mlockall failed: {os.strerror(err)} (errno {err}); raise RLIMIT_MEMLOCK or run with CAP_IPC_LOCK"
    return True, "MCL_CURRENT|MCL_FUTURE"


def setup_realtime(fifo_priority: int, cpu: int, mlockall: bool, gc_freeze: bool) -> list[dict[str, Any]]:
    """Apply what can be applied. Returns one record per step:
    {"step": ..., "applied": bool, "detail": ...}; the caller logs them."""
    out: list[dict[str, Any]] = []

    def rec(step: str, applied: bool, detail: str) -> None:
        out.append({"step": step, "applied": applied, "detail": detail})

    if cpu >= 0:
        try:
            os.sched_setaffinity(0, {cpu})
            rec("cpu_affinity", True, f"cpu {cpu}")
        except (OSError, ValueError) as exc:
            rec("cpu_affinity", False, f"cpu {cpu}: {exc}")
    else:
        rec("cpu_affinity", False, "not requested (cpu = -1)")
    if fifo_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
            rec("sched_fifo", True, f"priority {fifo_priority}")
        except (OSError, AttributeError) as exc:
            rec("sched_fifo", False, f"priority {fifo_priority}: {exc}")
    else:
        rec("sched_fifo", False, "not requested (fifo_priority = 0)")
    if mlockall:
        try:
            ok, detail = _mlockall()
        except OSError as exc:
            ok, detail = False, str(exc)
        rec("mlockall", ok, detail)
    else:
        rec("mlockall", False, "not requested")
    if gc_freeze:
        gc.collect()
        gc.freeze()
        gc.disable()
        rec("gc_freeze", True, f"gc.freeze() + gc.disable(); {gc.get_freeze_count()} objects frozen")
    else:
        rec("gc_freeze", False, "not requested")
    return out


def undo_realtime() -> None:
    """Back to normal scheduling (used before a slow shutdown step and by the bench)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    gc.enable()


def munlockall() -> None:
    """Undo mlockall (best effort; nothing to report)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.munlockall()
    except OSError:
        pass
