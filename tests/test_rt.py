"""The real-time clock pieces (controller.rt.clock, controller.rt.setup): absolute deadlines without drift, sleep
then spin, the overrun skip policy, the virtual clock, and the best-effort set-up
reporting every step. Nothing here measures real time."""

from __future__ import annotations

import gc

from controller.rt.clock import RtClock, VirtualClock, schedule
from controller.rt.setup import setup_realtime

T = 400_000  # ns


def test_schedule_skips_missed_periods_instead_of_bursting():
    t0 = 1_000_000
    assert schedule(5, t0 + 5 * T + 10, t0, T) == (5, 0)           # 10 ns late: run it
    assert schedule(5, t0 + 5 * T + T - 1, t0, T) == (5, 0)        # just inside its period
    assert schedule(5, t0 + 6 * T, t0, T) == (6, 1)                # the next deadline has come: skip 1
    assert schedule(5, t0 + 5 * T + 2.5 * T, t0, T) == (7, 2)      # 2.5 periods late: run 7, late 0.5 T


class FakeTime:
    """A monotonic clock that advances by `step` ns per reading and by the sleeps."""

    def __init__(self, step=1_000):
        self.t = 0
        self.step = step
        self.sleeps = []
        self.reads = 0

    def now(self):
        self.t += self.step
        self.reads += 1
        return self.t

    def sleep(self, s):
        self.sleeps.append(s)
        self.t += int(s * 1e9) + 30_000   # the OS wakes us 30 us late


def test_sleep_then_spin_reaches_the_deadline_exactly_and_sleeps_short_of_it():
    ft = FakeTime()
    clk = RtClock(spin_s=100e-6, now_ns=ft.now, sleep=ft.sleep)
    deadline = 1_000_000
    now = clk.wait_until(deadline)
    assert deadline <= now < deadline + 2 * ft.step        # woke within one clock reading of the deadline
    # slept until 100 us before the deadline (measured at t = 1 us)
    assert ft.sleeps == [(deadline - 100_000 - 1_000) * 1e-9]
    # past deadline: no sleep at all, returns at once
    n = len(ft.sleeps)
    now2 = clk.wait_until(deadline)
    assert len(ft.sleeps) == n and now2 > deadline


def test_absolute_deadlines_do_not_drift():
    ft = FakeTime(step=700)
    clk = RtClock(spin_s=50e-6, now_ns=ft.now, sleep=ft.sleep)
    t0 = 10_000
    for k in range(1000):
        now = clk.wait_until(t0 + k * T)
        late = now - (t0 + k * T)
        assert 0 <= late < 2 * 700
    # after 1000 ticks we are at 1000 T, not 1000 (T + overhead)
    assert ft.t < t0 + 1000 * T


def test_virtual_clock_lateness_is_injected_once():
    c = VirtualClock()
    c.add_lateness(1, 1e-3)
    assert c.wait_until(T) == T
    assert c.wait_until(2 * T) == 2 * T + 1_000_000
    assert c.wait_until(3 * T) == 2 * T + 1_000_000           # already past: no wait
    assert c.wait_until(10 * T) == 10 * T


def test_setup_reports_every_step_and_refusals(monkeypatch):
    import os
    was_enabled = gc.isenabled()

    def refuse(*a):
        raise PermissionError(1, "Operation not permitted")
    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "sched_setaffinity", refuse)
    rep = setup_realtime(fifo_priority=50, cpu=0, mlockall=False, gc_freeze=False)
    steps = {r["step"]: r for r in rep}
    assert set(steps) == {"cpu_affinity", "sched_fifo", "mlockall", "gc_freeze", "cpu_latency"}
    assert not steps["cpu_latency"]["applied"] and "not requested" in steps["cpu_latency"]["detail"]
    assert not steps["sched_fifo"]["applied"] and "not permitted" in steps["sched_fifo"]["detail"]
    assert not steps["cpu_affinity"]["applied"]
    assert steps["mlockall"]["detail"] == "not requested"
    assert gc.isenabled() == was_enabled


def test_cpu_latency_request_is_written_as_int32_and_held_until_released(tmp_path, monkeypatch):
    """PM QoS: the int32 goes to /dev/cpu_dma_latency and the request lasts while the
    descriptor is open; the report names the idle states it rules out."""
    import os
    import struct
    from controller.rt import setup as S
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    for k, (name, lat) in enumerate([("POLL", 0), ("C1", 2), ("C6", 133)]):
        d = tmp_path / "cpu0" / "cpuidle" / f"state{k}"
        d.mkdir(parents=True)
        (d / "name").write_text(name + "\n")
        (d / "latency").write_text(f"{lat}\n")
    monkeypatch.setattr(S, "CPU_DMA_LATENCY", str(dev))
    monkeypatch.setattr(S, "CPUIDLE_GLOB", str(tmp_path / "cpu{cpu}" / "cpuidle" / "state*"))
    try:
        # cpu = -1: pinning this (pytest's) thread would pin every later test's subprocesses
        rep = {r["step"]: r for r in S.setup_realtime(0, -1, False, False, cpu_latency_us=10)}
        r = rep["cpu_latency"]
        assert r["applied"], r
        assert struct.unpack("=i", dev.read_bytes()) == (10,)
        assert "C6 (133 us)" in r["detail"] and "C1" not in r["detail"]
        fd = S._qos_fd
        os.fstat(fd)                                   # held open: the request stands
    finally:
        S.undo_realtime()
    assert S._qos_fd == -1
    try:
        os.fstat(fd)
        raise AssertionError("the request's descriptor is still open after undo_realtime()")
    except OSError:
        pass


def test_cpu_latency_refused_is_reported_with_the_device_and_the_remedy(tmp_path, monkeypatch):
    from controller.rt import setup as S
    monkeypatch.setattr(S, "CPU_DMA_LATENCY", str(tmp_path / "missing" / "cpu_dma_latency"))
    rep = {r["step"]: r for r in S.setup_realtime(0, -1, False, False, cpu_latency_us=0)}
    r = rep["cpu_latency"]
    assert not r["applied"]
    assert "cpu_dma_latency" in r["detail"] and "No such file" in r["detail"] and "deploy.md" in r["detail"]
    assert S._qos_fd == -1
