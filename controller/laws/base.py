"""What every control law offers the loop.

`step(xr_m, x_m) -> current_a` is flat float arithmetic: no allocation, no logging,
no exceptions. The law owns its filters and its integrator (with anti-windup against
`current_limit_a`). The terms users want to see are plain attributes, updated by
every step, for telemetry: `u_p1`, `u_p2`, `integral` (NCTF) or the PD and
observer terms (PDDO), always under these three names (0.0 where meaningless).

`ff_a` is the feedforward current of this tick (controller.laws.feedforward), set by the
loop before step(); the law adds it to its own output before the clamp, so that the
anti-windup (NCTF) and the observer (PDDO) see the current actually commanded. It
stays 0.0 with feedforward off: x + 0.0 == x, the paper's laws unchanged.
`ff_dist_a` is the part of ff_a that compensates modelled disturbances (viscous and
friction forces); a disturbance observer subtracts it from the current it is fed, so
that it estimates only what the model missed instead of compensating friction twice.
"""

from __future__ import annotations

from abc import ABC, abstractmethod


#: the control laws by protocol name: the one list (registry, protocol, deployment
#: config, command line, experiments); deploy_config's Literal repeats it, and
#: tests/test_single_source.py fails when the two disagree
LAW_NAMES: tuple[str, ...] = ("ar-cm", "cm", "pddo-a", "pddo-b")


class Law(ABC):
    #: protocol name, one of LAW_NAMES
    name: str = ""

    def __init__(self, period_s: float, current_limit_a: float) -> None:
        self.period_s = float(period_s)
        self.current_limit_a = float(current_limit_a)
        self.u_p1 = 0.0
        self.u_p2 = 0.0
        self.integral = 0.0
        self.ff_a = 0.0
        self.ff_dist_a = 0.0
        self.at_limit = False        # the last step() held its output at +-current_limit_a (the supervisor counts it)

    @abstractmethod
    def reset(self, xr_m: float, x_m: float) -> None:
        """Forget all state (filters, integrator) so that the next step starts
        bumplessly from error `xr_m - x_m` at rest. Called on enable and on a law
        switch; not tick-safe."""

    def reference_jump(self, delta_m: float) -> None:
        """The reference jumps by `delta_m` at this tick (a step input). Laws whose
        derivative acts on e = xr - x move their filter memory with the jump so that a
        discontinuous reference is not differentiated: e' stays the error rate of the
        motion (-x' for a step), as on the paper's phase plane (Fig. 4a/4b, where the
        trajectories start at (e0, 0)). Called by the loop before step(); tick-safe."""

    @abstractmethod
    def step(self, xr_m: float, x_m: float) -> float:
        """One period: reference and measured position [m] -> current command [A],
        already clamped to +-current_limit_a."""

    def seed_current(self, current_a: float, xr_m: float, x_m: float) -> None:
        """After reset(xr_m, x_m): set the integrator or observer so that the next
        step at rest gives `current_a` (a bumpless law switch). Not tick-safe."""

    def hold_output(self, current_a: float) -> None:
        """The amplifier kept applying `current_a` (not what step() returned): laws that
        feed their own past output back (the PDDO observer) take this one instead."""

    def catch_up(self, xr0_m: float, xr1_m: float, x0_m: float, x1_m: float, missed: int, held_a: float) -> None:
        """`missed` periods passed without a tick (an overrun) between the samples
        (xr0, x0) and (xr1, x1), while the amplifier held `held_a`. Advance the law over
        them so that the next step() sees one period of change, not missed + 1 (no
        derivative kick) and the integrator integrates over the true interval: one
        step per missed period on the linearly interpolated samples, outputs discarded.
        Tick-safe; bounded by the stall limit (a longer gap is a fault)."""
        n = missed + 1
        dxr = (xr1_m - xr0_m) / n
        dx = (x1_m - x0_m) / n
        step = self.step
        hold = self.hold_output
        for j in range(1, n):
            step(xr0_m + j * dxr, x0_m + j * dx)
            hold(held_a)

