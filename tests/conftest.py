"""The whole suite runs with this machine's CPUs kept from halting when idle.

On the 2-vCPU VM this project is built and tested on, an idle vCPU halts (cpuidle driver
"none": HLT), and waking it is the hypervisor's job: on 2026-12-18 that made the
emulator's answer to an interferometer trigger take 380 us median and 7 ms at p99
(pty; `nctf emulate` blocks in select() between triggers), far past the 200 us frame
timeout, and the tests on the emulated stage failed for the machine, not the code (the
design experiment's records were refused as device stalls in 6 tries of 6). With one
SCHED_IDLE busy loop per CPU the same round trip took 156 us median, 274 us at p99
(docs/benchmarks.md, "The VM's wake-up latency"). SCHED_IDLE runs only when nothing else
wants the CPU, so the spinners take nothing from the loops under test; a stage PC gets
the same from its set-up (`idle=poll` or a cpu_dma_latency of 0 with a real cpuidle
driver: [rt] cpu_latency_us). No test asserts a timing figure (those are benchmarks).

NCTF_TEST_AWAKE=0 runs the suite without them. The spinners die with the pytest process
(PR_SET_PDEATHSIG), also when it is killed.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

_SPIN = r"""
import ctypes, os, signal, sys
ctypes.CDLL(None).prctl(1, signal.SIGKILL)          # PR_SET_PDEATHSIG: die with pytest
if os.getppid() != int(sys.argv[2]):
    sys.exit(0)                                     # pytest already gone
os.sched_setaffinity(0, {int(sys.argv[1])})
os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
while True:
    pass
"""


def _cpus() -> list[int]:
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return []


def _wanted() -> bool:
    return (sys.platform.startswith("linux") and os.environ.get("NCTF_TEST_AWAKE", "1") != "0"
            and hasattr(os, "SCHED_IDLE") and len(_cpus()) > 0)


def pytest_report_header(config: pytest.Config) -> str:
    if _wanted():
        return f"CPUs {_cpus()} kept from halting by one SCHED_IDLE busy loop each (tests/conftest.py)"
    return "CPUs left to halt when idle (NCTF_TEST_AWAKE=0 or not Linux)"


@pytest.fixture(scope="session", autouse=True)
def cpus_kept_awake():
    procs = []
    if _wanted():
        for cpu in _cpus():
            procs.append(subprocess.Popen([sys.executable, "-c", _SPIN, str(cpu), str(os.getpid())],
                                          stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                          stderr=subprocess.DEVNULL))
    yield procs
    for p in procs:
        p.kill()
    for p in procs:
        p.wait(10)
