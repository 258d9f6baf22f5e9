"""`nctf demo`: the main job on the emulated stage — the service demo (tools/service_demo.py):
serve on the sim backend, a client steps 1 mm and runs a 1 mm / 0.5 Hz sine, records the
telemetry, prints the metrics and the loop timing, writes the plots, stops cleanly."""

from __future__ import annotations

from tools.service_demo import add_arguments, run  # noqa: F401  (the subcommand interface)
