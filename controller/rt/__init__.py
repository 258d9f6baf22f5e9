"""Time for the loop: absolute-deadline and virtual clocks, the overrun policy, the process's real-time set-up."""
