"""The tick allocates nothing that outlives it and nothing that grows: the loop of the
service (sim backend + AR-CM + supervisor + recorder) under the virtual clock, checked
with the interpreter's own allocation counters (a leak or a per-tick container that is
kept would show; transient floats come from the float free list)."""

from __future__ import annotations

import gc
import sys
import tracemalloc

from controller.laws.design_data import load_design
from controller.laws.pddo import load_pddo_all
from controller.laws.registry import make_law
from controller.loop.recorder import Recorder
from controller.loop.supervisor import Limits, Supervisor
from controller.loop.tick import ControlLoop
from controller.loop.trajectory import Reference, Sine
from hal.registry import make_axis
from sim_backend.params import StageParams

T = 400e-6


def build(law_name: str):
    axis = make_axis("sim", {}, params=StageParams(sensor_noise_m=1e-9), seed=1)
    axis.configure(T)
    law = make_law(law_name, design=load_design("config/design/sim-default.toml"), pddo=load_pddo_all(),
                   period_s=T, current_limit_a=6.0)
    rec = Recorder(2500)            # a ring, as in the service: wraps many times below
    ref = Reference(0.0)
    loop = ControlLoop(axis, law, ref, Supervisor(axis, Limits()), rec, T)
    loop.enable()
    ref.set(Sine(0.0, 1e-3, 1.0, 0.0))
    return loop


def tick_allocations(loop, k0: int, n: int) -> tuple[int, int, int]:
    """Run ticks k0..k0+n-1 with the collector off: (bytes kept, transient peak bytes,
    allocated blocks kept), from tracemalloc and sys.getallocatedblocks. Every 1000th
    tick starts a burst of 25 stale frames (the hold and the catch-up after it)."""
    gc.collect()
    gc.disable()
    try:
        blocks0 = sys.getallocatedblocks()
        tracemalloc.start()
        base, _ = tracemalloc.get_traced_memory()
        for k in range(k0, k0 + n):
            if k % 1000 == 500:
                loop.axis.drop_frames(25)
            loop.tick(k)
        current, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        blocks1 = sys.getallocatedblocks()
    finally:
        gc.enable()
    return current - base, peak - base, blocks1 - blocks0


def test_tick_allocates_nothing_that_stays():
    for name in ("ar-cm", "pddo-b"):
        loop = build(name)
        for k in range(3000):          # warm up: every code path taken, ring wrapped
            if k == 1500:
                loop.axis.drop_frames(25)
            loop.tick(k)
        kept, transient, blocks = tick_allocations(loop, 3000, 10000)
        assert kept < 1024, f"{name}: {kept} B kept after 10000 ticks"
        assert transient < 4096, f"{name}: transient peak {transient} B"
        assert blocks < 64, f"{name}: {blocks} blocks kept"
