"""The one typed loader for the deployment TOML files (config/sim.toml,
config/emulated.toml, config/stage-pc.toml): loop period, backend, controller,
real-time settings, supervisor limits, command ranges, ZeroMQ endpoints, telemetry
batch size and logging. Built on hal.config: an unknown key, a wrong type or an
out-of-range value fails at start-up naming the file and the key.

Relative paths in a deployment file (design, controllers, hw_file) are resolved
against the directory of that file. Also here: the check that an unauthenticated
service binds loopback only (`check_endpoints`), and the deployment's axis
(`build_axis`), which the service and `nctf design` build the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import ipaddress

from config import resolve as resolve_config
from controller.loop.supervisor import Limits
from hal.config import rng
from hal.errors import ConfigError
from hal.interfaces import Axis
from hal import config as cfg
from sim_backend.params import StageParams


@dataclass(frozen=True)
class LoopSection:
    backend: Literal["sim", "hw"] = "sim"
    period_s: float = field(default=400e-6, metadata=rng(50e-6, 0.1, "loop period T"))
    #: a Literal for the strict loader: controller.laws.base.LAW_NAMES (tests/test_single_source.py)
    controller: Literal["ar-cm", "cm", "pddo-a", "pddo-b"] = "ar-cm"
    #: NCTF design file; if it does not exist the paper's design is used (logged)
    design: str = "design/sim-default.toml"
    #: PDDO parameters (controllers.toml); if it does not exist PDDO laws are unavailable
    controllers: str = "controllers.toml"
    #: the hw backend's [hw] table lives in this file (backend = "hw" only)
    hw_file: str = ""
    seed: int = field(default=0, metadata=rng(0, 2**31 - 1, "sim backend noise seed"))
    #: controller switch while active needs the reference at rest and |e| below this
    switch_error_m: float = field(default=1e-6, metadata=rng(0.0, 1e-3))
    #: feedforward from the reference (controller.laws.feedforward, beyond the paper) at start-up;
    #: needs a [feedforward] table in the design file. Switchable by the `controller` command.
    feedforward: bool = False


@dataclass(frozen=True)
class RtSection:
    fifo_priority: int = field(default=80, metadata=rng(0, 99, "SCHED_FIFO priority; 0: do not ask"))
    cpu: int = field(default=-1, metadata=rng(-1, 1023, "pin to this CPU; -1: do not pin"))
    mlockall: bool = True
    gc_freeze: bool = True
    spin_s: float = field(default=100e-6, metadata=rng(0.0, 0.1, "spin (busy-wait) the last part before a deadline, while active"))
    #: PM QoS (controller.rt.setup.hold_cpu_latency): no CPU sleeps in an idle state that
    #: takes longer than this to leave while the loop runs; -1: do not ask
    cpu_latency_us: int = field(default=0, metadata=rng(-1, 10**6, "longest CPU wake-up from idle [us] while the loop runs; -1: do not ask"))
    #: false: overruns are counted, skipped and reported but never a fault. Only for tests
    #: of behaviour on a shared machine (tests/test_end_to_end_hw.py); never on a stage PC
    overrun_fault: bool = True
    overrun_fault_count: int = field(default=20, metadata=rng(1, 10**6, "more than this many overruns ..."))
    overrun_window_s: float = field(default=1.0, metadata=rng(1e-3, 3600.0, "... within this window is a fault"))
    overrun_summary_s: float = field(default=1.0, metadata=rng(0.1, 3600.0, "overrun summaries at most this often"))
    #: one wake-up later than this while active is fault `stall` (the drive held a stale
    #: current that long); keep it below the drive's own watchdog
    max_stall_s: float = field(default=20e-3, metadata=rng(1e-3, 10.0, "longest tolerated wake-up delay"))
    #: no message from the front-end for this long: it is gone, the core holds the stage
    frontend_timeout_s: float = field(default=1.0, metadata=rng(0.05, 60.0))
    #: status snapshots core -> front-end per second (what `status` answers with)
    core_status_hz: float = field(default=50.0, metadata=rng(1.0, 1000.0))
    #: pin the front-end process to this CPU; -1: do not pin
    frontend_cpu: int = field(default=-1, metadata=rng(-1, 1023))
    #: the front-end's nice value (SCHED_OTHER, its threads and zmq's): below 0 it keeps
    #: answering status and estop while other programs load the machine; needs
    #: CAP_SYS_NICE (refused: logged, it runs at its inherited value)
    frontend_nice: int = field(default=-10, metadata=rng(-20, 19, "nice value of the front-end process"))


@dataclass(frozen=True)
class CommandLimits:
    """Ranges of command arguments (out_of_range outside them)."""
    v_max_m_per_s: float = field(default=0.1, metadata=rng(1e-6, 10.0, "largest move v_max"))
    a_max_m_per_s2: float = field(default=5.0, metadata=rng(1e-6, 1e3, "largest move a_max"))
    sine_amplitude_m: float = field(default=10e-3, metadata=rng(0.0, 22e-3, "largest sine amplitude"))
    sine_frequency_hz: float = field(default=50.0, metadata=rng(1e-3, 1250.0, "largest sine frequency"))
    sine_cycles_max: float = field(default=1e6, metadata=rng(1.0, 1e9))
    trajectory_points_max: int = field(default=100_000, metadata=rng(2, 10**7))
    trajectory_dt_max_s: float = field(default=1.0, metadata=rng(1e-6, 3600.0))
    #: move / sine / trajectory: the current their acceleration, viscous and friction force
    #: need (identified K and friction, controller.loop.feasibility) must stay below this share of
    #: [limits] current_clamp_a; the rest is left to the feedback
    current_fraction: float = field(default=0.8, metadata=rng(0.01, 1.0, "share of the current clamp for the reference"))
    #: `stop` (and the loss of the controlling client): decelerate at least this hard; more
    #: if the motion itself does (a move stops before its target) or the soft travel needs it
    stop_a_m_per_s2: float = field(default=0.5, metadata=rng(1e-3, 1e3, "safe-stop deceleration"))


@dataclass(frozen=True)
class ZmqSection:
    command: str = "tcp://127.0.0.1:5555"
    telemetry: str = "tcp://127.0.0.1:5556"
    batch_ticks: int = field(default=25, metadata=rng(1, 10000, "ticks per telemetry batch"))
    telemetry_hwm: int = field(default=200, metadata=rng(1, 10**6, "send high-water mark, messages"))
    status_hz: float = field(default=5.0, metadata=rng(0.1, 100.0, "sta messages per second"))
    max_request_bytes: int = field(default=1 << 20, metadata=rng(64, 1 << 28))
    commands_per_tick: int = field(default=4, metadata=rng(1, 100, "requests handled per tick at most"))
    ring_batches: int = field(default=400, metadata=rng(2, 10**6, "recorder ring, in batches"))
    #: per-client token bucket (front-end): requests per second and burst, beyond: busy
    client_rate_hz: float = field(default=200.0, metadata=rng(0.1, 1e6))
    client_burst: int = field(default=50, metadata=rng(1, 10**6))
    #: distinct command clients tracked at once (idle ones are forgotten after 10 s)
    max_clients: int = field(default=64, metadata=rng(1, 10**5))
    #: telemetry subscriptions applied at once (only prefixes of tlm/evt/sta count)
    max_subscriptions: int = field(default=256, metadata=rng(1, 10**6))
    #: requests forwarded to the core and not yet answered, at most (beyond: busy)
    pending_max: int = field(default=64, metadata=rng(1, 10**4))


@dataclass(frozen=True)
class AuthSection:
    """Who may connect (controller.service.auth, docs/deploy.md "Network access")."""
    #: the service's CURVE certificate, NAME.key_secret (mode 0600); "" = no keys: loopback only
    server_key: str = ""
    #: allow-list TOML: [clients.NAME] role = "operator" | "observer", public_key = "NAME.key"
    clients: str = ""
    #: without keys: the role of every (loopback) client
    local_role: Literal["operator", "observer"] = "operator"
    #: control lapses this long after the holder's last request (then: a decelerated stop)
    lease_s: float = field(default=2.0, metadata=rng(0.1, 3600.0, "control lease"))


@dataclass(frozen=True)
class LogSection:
    level: Literal["debug", "info", "warning", "error"] = "info"
    file: str = ""  # "" = stderr


@dataclass(frozen=True)
class DeployConfig:
    loop: LoopSection = field(default_factory=LoopSection)
    rt: RtSection = field(default_factory=RtSection)
    limits: Limits = field(default_factory=Limits)
    commands: CommandLimits = field(default_factory=CommandLimits)
    zmq: ZmqSection = field(default_factory=ZmqSection)
    auth: AuthSection = field(default_factory=AuthSection)
    log: LogSection = field(default_factory=LogSection)
    stage: StageParams = field(default_factory=StageParams)
    #: the raw [stage] table (what the sim backend factory takes)
    stage_table: dict[str, Any] = field(default_factory=dict)
    #: the hw backend's [hw] table, read from loop.hw_file
    hw_table: dict[str, Any] = field(default_factory=dict)
    hw_path: str = ""
    #: directory the relative paths are resolved against
    base_dir: str = "."
    path: str = "<config>"

    def resolve(self, rel: str) -> Path:
        p = Path(rel)
        return p if p.is_absolute() else Path(self.base_dir) / p


_SECTIONS = {"loop": LoopSection, "rt": RtSection, "limits": Limits, "commands": CommandLimits,
             "zmq": ZmqSection, "auth": AuthSection, "log": LogSection, "stage": StageParams}


def from_mapping(data: dict[str, Any], where: str = "<config>", base_dir: str = ".") -> DeployConfig:
    unknown = sorted(set(data) - set(_SECTIONS) - {"hw"})
    if unknown:
        raise ConfigError(f"{where}: unknown section [{unknown[0]}]{cfg.did_you_mean(unknown[0], [*_SECTIONS, 'hw'])}; "
                          f"known sections: {', '.join(_SECTIONS)}, hw")
    parts: dict[str, Any] = {}
    for name, cls in _SECTIONS.items():
        parts[name] = cfg.from_mapping(cls, data.get(name, {}), f"{where} [{name}]")
    out = DeployConfig(**parts, stage_table=dict(data.get("stage", {})), base_dir=base_dir, path=where)
    lim = out.limits
    if lim.current_clamp_a > out.stage.current_limit_a:
        raise ConfigError(f"{where} [limits]: key 'current_clamp_a' = {lim.current_clamp_a} exceeds "
                          f"[stage] current_limit_a = {out.stage.current_limit_a}")
    if lim.current_fault_a > lim.current_clamp_a:
        raise ConfigError(f"{where} [limits]: key 'current_fault_a' = {lim.current_fault_a} exceeds "
                          f"'current_clamp_a' = {lim.current_clamp_a}: the laws' output is clamped there, so the "
                          f"current fault could never trip (to clamp without a fault, raise current_fault_ticks)")
    if lim.travel_trip_m >= out.stage.travel_limit_m:
        raise ConfigError(f"{where} [limits]: keys 'soft_travel_m' + 'travel_margin_m' = {lim.soft_travel_m} + "
                          f"{lim.travel_margin_m} m (where the travel fault trips) must lie inside the travel "
                          f"range +-{out.stage.travel_limit_m} m")
    if out.rt.spin_s >= out.loop.period_s:
        raise ConfigError(f"{where} [rt]: key 'spin_s' = {out.rt.spin_s} must be below [loop] period_s")
    au = out.auth
    if au.server_key and not au.clients:
        raise ConfigError(f"{where} [auth]: key 'server_key' needs key 'clients' (the allow-list file)")
    if au.clients and not au.server_key:
        raise ConfigError(f"{where} [auth]: key 'clients' needs key 'server_key' (nctf keys new NAME)")
    if au.server_key:
        out = _replace(out, auth=_replace(au, server_key=str(out.resolve(au.server_key)),
                                          clients=str(out.resolve(au.clients))))
    check_endpoints({"command": out.zmq.command, "telemetry": out.zmq.telemetry}, bool(au.server_key), where)
    if "hw" in data and out.loop.hw_file:
        raise ConfigError(f"{where}: give the [hw] table inline or [loop] hw_file, not both")
    if out.loop.backend == "hw":
        if "hw" in data:             # inline [hw] table
            hw_path, table = where, data["hw"]
        elif out.loop.hw_file:       # a file holding only the [hw] table
            hw_path = str(out.resolve(out.loop.hw_file))
            hw = cfg.read_toml(hw_path)
            if set(hw) != {"hw"}:
                raise ConfigError(f"{hw_path}: must hold exactly one [hw] table, has {sorted(hw)}")
            table = hw["hw"]
        else:
            raise ConfigError(f"{where} [loop]: backend = \"hw\" needs a [hw] table or key 'hw_file'")
        from drivers.config import hw_config, with_resolved_paths
        table = with_resolved_paths(table, Path(hw_path).parent)
        hw_config(table, f"{hw_path} [hw]")   # strict check now: fail at start-up naming file and key
        out = _replace(out, hw_table=dict(table), hw_path=hw_path)
    elif "hw" in data:
        raise ConfigError(f"{where}: a [hw] table needs [loop] backend = \"hw\"")
    return out


def _replace(obj: DeployConfig, **kw: Any) -> DeployConfig:
    import dataclasses
    return dataclasses.replace(obj, **kw)


def load(path: str | Path) -> DeployConfig:
    """`path` is a file, or the name of a bundled config ("sim", config.resolve)."""
    path = resolve_config(path, missing_ok=True)
    return from_mapping(cfg.read_toml(path), str(path), str(path.parent))


# -- endpoints: loopback or authenticated (docs/deploy.md, "Network access") ----------------------------------------------------------------------------------
def is_local_endpoint(endpoint: str) -> bool:
    """True for ipc://, inproc:// and tcp:// on a loopback address or `lo`."""
    if endpoint.startswith(("ipc://", "inproc://")):
        return True
    if not endpoint.startswith("tcp://"):
        return False                                   # pgm, udp, ws, ...: never local
    hostport = endpoint[len("tcp://"):]
    if ";" in hostport:                                # source;destination: judge the bound side
        hostport = hostport.split(";", 1)[1]
    host = hostport.rsplit(":", 1)[0]
    host = host.strip("[]")
    if host in ("localhost", "lo"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False                                   # "*", an interface name, a host name


def endpoint_problem(endpoint: str) -> str:
    """What is wrong with an endpoint the service would bind ("" = nothing): libzmq takes
    tcp://HOST:99999 and binds some other port, so the port is checked here."""
    if endpoint.startswith(("ipc://", "inproc://")):
        return "" if endpoint.split("://", 1)[1] else "no path after the scheme"
    if not endpoint.startswith("tcp://"):
        return "the service binds tcp://HOST:PORT or ipc://PATH only"
    hostport = endpoint[len("tcp://"):].split(";")[-1]
    host, sep, port = hostport.rpartition(":")
    if not sep or not host.strip("[]"):
        return "expected tcp://HOST:PORT"
    if port == "*":
        return ""                                      # any free port (tests, benchmarks)
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        return f"port {port!r} is not a TCP port (1-65535, or * or 0 for any free one)"
    return ""


def check_endpoints(endpoints: dict[str, str], keyed: bool, where: str) -> None:
    """ConfigError naming the endpoint unless it is well formed and local, or the
    service has keys."""
    for key, ep in endpoints.items():
        problem = endpoint_problem(ep)
        if problem:
            raise ConfigError(f"{where}: [zmq] {key} = {ep!r}: {problem}")
    if keyed:
        return
    for key, ep in endpoints.items():
        if not is_local_endpoint(ep):
            raise ConfigError(
                f"{where}: [zmq] {key} = {ep!r} is not a loopback address, and the service has no keys: "
                f"a non-loopback address is served only with CURVE authentication. Add to the config\n"
                f"    [auth]\n    server_key = \"keys/server.key_secret\"   # nctf keys new server --dir keys\n"
                f"    clients = \"keys/clients.toml\"        # allow-list: [clients.NAME] role, public_key\n"
                f"or bind tcp://127.0.0.1:PORT (docs/deploy.md, \"Network access\")")


# -- the deployment's axis -----------------------------------------------------------------------
def build_axis(cfg: DeployConfig) -> Axis:
    """The deployment's axis, configured by its [stage] (sim) or [hw] table."""
    from hal.registry import make_axis
    if cfg.loop.backend == "sim":
        return make_axis("sim", cfg.stage_table, seed=cfg.loop.seed)
    return make_axis("hw", cfg.hw_table, where=f"{cfg.hw_path} [hw]")
