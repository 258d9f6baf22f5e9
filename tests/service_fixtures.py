"""Shared helpers of the service tests: an in-process Service on the sim backend under
a VirtualClock (no sockets, no sleeping, deterministic)."""

from __future__ import annotations

import io
import json
import tomllib
from pathlib import Path

from controller import deploy_config

from controller.rt.clock import VirtualClock
from controller.service.core import Service
from controller.service import logs
from controller.service import protocol as P

ROOT = Path(__file__).resolve().parents[1]
SIM_TOML = ROOT / "config" / "sim.toml"


def sim_config(**sections):
    """config/sim.toml with some keys replaced: sim_config(limits={"following_error_m": 1e-5})."""
    data = tomllib.loads(SIM_TOML.read_text())
    for name, kv in sections.items():
        data.setdefault(name, {}).update(kv)
    return deploy_config.from_mapping(data, str(SIM_TOML), str(SIM_TOML.parent))


class Harness:
    def __init__(self, clock=None, laws=None, **sections) -> None:
        self.log_stream = io.StringIO()
        self.clock = clock or VirtualClock()
        self.svc = Service(sim_config(**sections), clock=self.clock, laws=laws,
                           log=logs.logger_to(self.log_stream))

    def cmd(self, cmd, **args):
        return self.svc.handle_raw(P.pack({"cmd": cmd, **args}))

    def raw(self, raw: bytes):
        return self.svc.handle_raw(raw)

    def ticks(self, n):
        self.svc.run_ticks(n)

    def trace(self):
        return self.svc.recorder.trace()

    def log_events(self):
        return [json.loads(ln) for ln in self.log_stream.getvalue().splitlines() if ln.strip()]
