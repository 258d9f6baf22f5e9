"""Best-effort real-time set-up of a loop process (SCHED_FIFO, CPU affinity, mlockall,
gc.freeze + gc.disable, a CPU wake-up latency request), each step reported as applied
or refused, never silently assumed; and its undoing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import glob
import os
import struct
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


#: Linux PM QoS: while a process holds this device open with an int32 written to it, no
#: CPU enters an idle state whose exit latency [us] is above that value (what cyclictest
#: does by default). Closing it, or the process ending in any way, drops the request.
CPU_DMA_LATENCY = "/dev/cpu_dma_latency"
CPUIDLE_GLOB = "/sys/devices/system/cpu/cpu{cpu}/cpuidle/state*"
_qos_fd = -1


def _idle_states(cpu: int) -> list[tuple[str, int]]:
    """(name, exit latency [us]) of the idle states cpuidle offers on `cpu` (empty: no
    cpuidle driver, e.g. a VM guest that halts, where the request changes nothing)."""
    out = []
    for d in sorted(glob.glob(CPUIDLE_GLOB.format(cpu=max(cpu, 0)))):
        try:
            with open(os.path.join(d, "name")) as fn, open(os.path.join(d, "latency")) as fl:
                out.append((fn.read().strip(), int(fl.read().strip())))
        except (OSError, ValueError):
            continue
    return out


def hold_cpu_latency(max_us: int, cpu: int = -1) -> tuple[bool, str]:
    """Ask the kernel to keep every CPU out of idle states that take longer than
    `max_us` to wake from, until release_cpu_latency() or the process ends. The deep
    C-states of a PC take 50-200 us to leave: one such wake-up is a third of the 400 us
    period. (applied, detail naming the idle states it rules out)."""
    global _qos_fd
    release_cpu_latency()
    states = _idle_states(cpu)
    try:
        fd = os.open(CPU_DMA_LATENCY, os.O_WRONLY)
    except OSError as exc:
        return False, (f"{CPU_DMA_LATENCY}: {exc.strerror}; without it the CPU may sleep in deep idle states "
                       f"between ticks (docs/deploy.md: a udev rule or tuned's latency-performance profile)")
    try:
        os.write(fd, struct.pack("=i", max_us))
    except OSError as exc:
        os.close(fd)
        return False, f"{CPU_DMA_LATENCY}: writing {max_us} us: {exc.strerror}"
    _qos_fd = fd
    if not states:
        where = "no cpuidle driver on this machine: nothing to rule out (a VM guest halts its vCPU instead)"
    else:
        ruled = [f"{n} ({lat} us)" for n, lat in states if lat > max_us]
        where = ("rules out " + ", ".join(ruled)) if ruled else "no idle state is deeper than that"
    return True, f"at most {max_us} us to wake ({CPU_DMA_LATENCY} held open): {where}"


def release_cpu_latency() -> None:
    """Drop the latency request (the kernel drops it too when the process ends)."""
    global _qos_fd
    fd, _qos_fd = _qos_fd, -1
    if fd >= 0:
        try:
            os.close(fd)
        except OSError:
            pass


def setup_realtime(fifo_priority: int, cpu: int, mlockall: bool, gc_freeze: bool,
                   cpu_latency_us: int = -1) -> list[dict[str, Any]]:
    """Apply what can be applied. Returns one record per step:
    {"step": ..., "applied": bool, "detail": ...}; the caller logs them.
    `cpu_latency_us` >= 0: hold that wake-up latency request (hold_cpu_latency)."""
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
    if cpu_latency_us >= 0:
        rec("cpu_latency", *hold_cpu_latency(cpu_latency_us, cpu))
    else:
        rec("cpu_latency", False, "not requested (cpu_latency_us = -1)")
    return out


def undo_realtime() -> None:
    """Back to normal scheduling (used before a slow shutdown step and by the bench)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    release_cpu_latency()
    gc.enable()


def munlockall() -> None:
    """Undo mlockall (best effort; nothing to report)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.munlockall()
    except OSError:
        pass
