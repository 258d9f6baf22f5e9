"""The emulated stage in real time as devices: the friction plant of eq. 1
(sim_backend.plant.FrictionStage) behind the interferometer board on a pseudo-terminal
and the CiA 402 amplifier (a CANopen node from config/eds/nctf-emu-vcm.eds,
sim_backend.canopen_drive) on a socketcand-protocol CAN server on 127.0.0.1, so the `hw`
backend's real drivers run end to end without hardware.

One selector loop (pty master, TCP sockets, a wake-up pipe) in one thread; the plant is
advanced from the last event to `now` at every event. Fault injection: `command(line)`
in-process, or the same line protocol on a 127.0.0.1 TCP port (see docs/devices.md).
"""

from __future__ import annotations

import dataclasses
import heapq
import json
import os
import pty
import select
import selectors
import socket
import threading
import time
import tty
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from config import bundled, resolve as resolve_config
from hal.config import from_mapping, path_in_file, read_toml, rng
from hal.errors import ConfigError, NctfError
from sim_backend.canopen_drive import CanopenDrive
from sim_backend.devices import Faults, InterferometerBoard
from sim_backend.params import StageParams
from sim_backend.socketcand_server import SocketcandClient


@dataclass(frozen=True)
class EmulatorConfig:
    pty_link: str = field(default="/tmp/nctf-interferometer", metadata=rng(doc="symlink to the pty slave ('' = none)"))
    serial_tcp_host: str = field(default="127.0.0.1", metadata=rng(doc="the board on raw TCP too: address (loopback only)"))
    serial_tcp_port: int = field(default=-1, metadata=rng(-1, 65535, "the board on raw TCP too, as a serial device "
                                                          "server's raw mode (pyserial socket://): -1 = off, 0 = any free"))
    identity: str = field(default="NCTF-EMU interferometer axis board v1", metadata=rng(doc="answer to 'I'"))
    can_host: str = field(default="127.0.0.1", metadata=rng(doc="socketcand server address (loopback only)"))
    can_port: int = field(default=29536, metadata=rng(0, 65535, "socketcand server port (0 = any free)"))
    can_channel: str = field(default="can0", metadata=rng(doc="bus name the server accepts in '< open >'"))
    control_host: str = field(default="127.0.0.1", metadata=rng(doc="fault-injection endpoint address"))
    control_port: int = field(default=29537, metadata=rng(0, 65535, "fault-injection port (0 = any free)"))
    node_id: int = field(default=1, metadata=rng(1, 127, "CANopen node id of the drive"))
    period_s: float = field(default=400e-6, metadata=rng(1e-6, 1.0, "integration period of the plant (sub-steps inside)"))
    eds: str = field(default="", metadata=rng(doc="EDS of the emulated drive ('' = config/eds/nctf-emu-vcm.eds)"))
    boot_delay_s: float = field(default=0.2, metadata=rng(0.0, 10.0, "power-on / NMT reset -> boot-up message"))
    overcurrent_trip_a: float = field(default=6.5, metadata=rng(0.0, 100.0, "target beyond this -> EMCY 0x2310"))
    max_advance_s: float = field(default=1.0, metadata=rng(1e-3, 100.0, "longest single plant advance (after a stall)"))
    plant_lead: bool = field(default=True, metadata=rng(doc="advance the plant to the next SYNC instant as soon as "
                                                        "its current is known (Emulator._plant_lead)"))
    seed: int = field(default=0, metadata=rng(0, 2**31, "plant noise seed"))
    rt_priority: int = field(default=0, metadata=rng(0, 99, "SCHED_FIFO priority of the emulator thread (0 = normal); best effort"))


@dataclass(frozen=True)
class EmulatorFile:
    emulator: EmulatorConfig = field(default_factory=EmulatorConfig)
    stage: StageParams = field(default_factory=StageParams)


#: the bundled config/eds/nctf-emu-vcm.eds (package data of the `config` package)
DEFAULT_EDS = bundled("eds/nctf-emu-vcm.eds")


def load_emulator_config(path: str | Path) -> EmulatorFile:
    """`path` is a file, or the name of a bundled config ("emulator", config.resolve)."""
    path = resolve_config(path, missing_ok=True)
    out = from_mapping(EmulatorFile, read_toml(path), str(path))
    if out.emulator.eds:            # relative to the config file, as every path in one
        out = dataclasses.replace(out, emulator=dataclasses.replace(
            out.emulator, eds=path_in_file(out.emulator.eds, path.parent)))
    return out


def _loopback_only(host: str, what: str) -> None:
    if host not in ("127.0.0.1", "localhost", "::1"):
        raise ConfigError(f"{what} = {host!r}: the emulator serves loopback only (127.0.0.1)")


class Emulator:
    """Start with `start()` (background thread) or `run()` (this thread, until `stop()`)."""

    def __init__(self, cfg: EmulatorConfig | None = None, params: StageParams | None = None,
                 plant: Any = None) -> None:
        self.cfg = cfg = cfg or EmulatorConfig()
        self.params = params = params or StageParams()
        _loopback_only(cfg.can_host, "can_host")
        _loopback_only(cfg.control_host, "control_host")
        _loopback_only(cfg.serial_tcp_host, "serial_tcp_host")
        if plant is None:
            from sim_backend.plant import FrictionStage
            plant = FrictionStage(params, cfg.period_s, seed=cfg.seed)
        self.plant = plant
        self.faults = Faults()
        self._lock = threading.RLock()
        self._t_last = time.monotonic()
        self._timers: list[tuple[float, int, Any]] = []   # (due, n, callable)
        self._n = 0
        self.board = InterferometerBoard(plant, self.faults, cfg.identity, self._sync, self._emit_serial)
        self.drive = CanopenDrive(plant, self.faults, cfg.node_id, params, cfg.eds or str(DEFAULT_EDS),
                                  self._sync, self._emit_can, boot_delay_s=cfg.boot_delay_s,
                                  overcurrent_trip_a=cfg.overcurrent_trip_a)
        self.drive.sync_listener = self._sync_heard         # the trigger's instant (devices.py)
        self._can_rx_s = 0.0
        self.plant_lead = cfg.plant_lead     # the `plant_lead` command switches it (benchmarks)
        self.drive.power_on(time.monotonic())
        self._can_clients: list[SocketcandClient] = []
        self._ctl_clients: dict[socket.socket, str] = {}
        self._thread: threading.Thread | None = None
        self._running = False
        self.rt_applied = "not started"
        self._sel = selectors.DefaultSelector()
        # pty: keep the slave open ourselves so the master never sees EIO between clients
        self._master, self._slave = pty.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        # the board's links: the pty master, and the TCP client when serial_tcp_port is on;
        # the board answers on the link that spoke last (one board, one client at a time)
        self._serial_fds = [self._master]
        self._serial_out = self._master
        self._serial_conn: socket.socket | None = None
        self.pty_path = os.ttyname(self._slave)
        self.pty_link = ""
        self._can_srv = self._listen(cfg.can_host, cfg.can_port, "socketcand")
        self._ctl_srv = self._listen(cfg.control_host, cfg.control_port, "fault-injection")
        self.can_port = self._can_srv.getsockname()[1]
        self.control_port = self._ctl_srv.getsockname()[1]
        self._serial_srv: socket.socket | None = None
        self.serial_tcp_port = -1
        if cfg.serial_tcp_port >= 0:
            self._serial_srv = self._listen(cfg.serial_tcp_host, cfg.serial_tcp_port, "serial TCP")
            self.serial_tcp_port = self._serial_srv.getsockname()[1]
        # the link last, once every port is ours: an emulator that cannot start (another
        # one holds the ports) must not point a running one's link at its own dead pty
        if cfg.pty_link:
            link = Path(cfg.pty_link)
            if link.is_symlink():
                link.unlink()
            elif link.exists():
                raise NctfError(f"pty_link {link} exists and is not a symlink; refusing to replace it")
            try:
                link.symlink_to(self.pty_path)
            except OSError as exc:
                raise NctfError(f"pty_link {link}: {exc}") from None
            self.pty_link = str(link)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._sel.register(self._master, selectors.EVENT_READ, "serial")
        if self._serial_srv is not None:
            self._sel.register(self._serial_srv, selectors.EVENT_READ, "serial_srv")
        self._sel.register(self._can_srv, selectors.EVENT_READ, "can_srv")
        self._sel.register(self._ctl_srv, selectors.EVENT_READ, "ctl_srv")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")

    @staticmethod
    def _listen(host: str, port: int, what: str) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            s.close()
            raise NctfError(f"{what} endpoint {host}:{port}: {exc} (another emulator running?)") from None
        s.listen(8)
        s.setblocking(False)
        return s

    # -- plant time ----------------------------------------------------------------------------
    def _sync(self, now: float) -> float:
        """The plant to time `now` (never back: it may be ahead, _plant_lead); returns its time."""
        dt = now - self._t_last
        if dt > 0.0:
            self.plant.advance(min(dt, self.cfg.max_advance_s))
            self._t_last = now
        return self._t_last

    def _plant_lead(self, now: float) -> float:
        """Where the plant may be advanced to while this process waits: to the next
        SYNC instant once this period's SYNC is in (SyncGrid.lead), when the drive
        latches its RPDO at SYNC and so holds the current until then. A trigger heard
        after it then costs no integration: its answer is the count at hand (the
        answer's latency is the frame's, which the driver's short timeout watches).
        An event in between (a fault, an injected force) takes effect at the plant's
        time, at most a period late."""
        if not self.plant_lead or not self.drive.holds_between_syncs():
            return now
        return self.board.grid.lead(now)

    # -- outputs -----------------------------------------------------------------------------------
    def _emit_serial(self, data: bytes, delay_s: float) -> None:
        fd = self._serial_out
        if delay_s > 0.0:
            self._at(time.monotonic() + delay_s, lambda: self._write_serial(fd, data))
        else:
            self._write_serial(fd, data)

    def _write_serial(self, fd: int, data: bytes) -> None:
        if fd not in self._serial_fds:
            return     # that TCP client left before the frame was due
        try:
            os.write(fd, data)
        except OSError:
            pass   # nobody reading and the buffer full: the line drops it

    def _emit_can(self, cob: int, data: bytes, delay_s: float) -> None:
        if delay_s > 0.0:
            self._at(time.monotonic() + delay_s, lambda: self._bus_out(cob, data))
        else:
            self._bus_out(cob, data)

    def _bus_out(self, cob: int, data: bytes, sender: SocketcandClient | None = None) -> None:
        gone = False
        for c in self._can_clients:
            if c is not sender:
                c.send_frame(cob, data)
                gone = gone or c.closed
        if gone:
            for c in [c for c in self._can_clients if c.closed and c is not sender]:
                self._drop_can_client(c)

    def _at(self, due: float, fn: Any) -> None:
        self._n += 1
        heapq.heappush(self._timers, (due, self._n, fn))

    # -- inputs --------------------------------------------------------------------------------------
    def _on_can_frame(self, client: SocketcandClient, cob: int, data: bytes) -> None:
        self._bus_out(cob, data, sender=client)        # other listeners on the bus see it too
        self._can_rx_s = client.rx_s
        self.drive.on_frame(cob, data, time.monotonic())

    def _sync_heard(self, now: float, period_s: float) -> None:
        """The drive heard a SYNC: the board's lattice takes the instant it reached this
        host (the kernel's stamp), not `now`, when this process got round to it."""
        stamp = self._can_rx_s
        self.board.note_sync(stamp if 0.0 < stamp <= now else now, period_s)

    def _handle(self, key: selectors.SelectorKey) -> None:
        tag = key.data
        if tag == "serial":
            fd = key.fd
            try:
                data = os.read(fd, 4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                data = b"" if fd != self._master else None
            if data is None:
                return
            if not data:
                if fd != self._master:
                    self._drop_serial_conn()        # the TCP client left
                return
            self._serial_out = fd
            self.board.on_bytes(data, time.monotonic())
        elif tag == "serial_srv":
            try:
                sock, _ = self._serial_srv.accept()
            except BlockingIOError:
                return
            self._drop_serial_conn()                # one client, as a device server's raw mode
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.setblocking(False)
            self._serial_conn = sock
            self._serial_fds.append(sock.fileno())
            self._sel.register(sock, selectors.EVENT_READ, "serial")
        elif tag == "can_srv":
            try:
                sock, _ = self._can_srv.accept()
            except BlockingIOError:
                return
            client = SocketcandClient(sock, self.cfg.can_channel, self._on_can_frame)
            self._can_clients.append(client)
            self._sel.register(sock, selectors.EVENT_READ, client)
        elif tag == "ctl_srv":
            try:
                sock, _ = self._ctl_srv.accept()
            except BlockingIOError:
                return
            sock.settimeout(1.0)
            self._ctl_clients[sock] = ""
            self._sel.register(sock, selectors.EVENT_READ, "ctl")
        elif tag == "ctl":
            self._on_ctl(key.fileobj)
        elif tag == "wake":
            try:
                os.read(self._wake_r, 512)
            except BlockingIOError:
                pass
        elif isinstance(tag, SocketcandClient):
            tag.on_readable()
            if tag.closed:
                self._drop_can_client(tag)

    def _drop_serial_conn(self) -> None:
        sock, self._serial_conn = self._serial_conn, None
        if sock is None:
            return
        fd = sock.fileno()
        if fd in self._serial_fds:
            self._serial_fds.remove(fd)
        if self._serial_out == fd:
            self._serial_out = self._master
        try:
            self._sel.unregister(sock)
        except (KeyError, ValueError):
            pass
        sock.close()

    def _drop_can_client(self, client: SocketcandClient) -> None:
        try:
            self._sel.unregister(client.sock)
        except (KeyError, ValueError):
            pass
        if client in self._can_clients:
            self._can_clients.remove(client)
        client.close()

    def _on_ctl(self, sock: socket.socket) -> None:
        try:
            chunk = sock.recv(4096)
        except OSError:
            chunk = b""
        if not chunk:
            self._sel.unregister(sock)
            self._ctl_clients.pop(sock, None)
            sock.close()
            return
        buf = self._ctl_clients.get(sock, "") + chunk.decode("utf-8", "replace")
        *lines, rest = buf.split("\n")
        self._ctl_clients[sock] = rest
        for line in lines:
            if line.strip():
                try:
                    sock.sendall((self._command(line) + "\n").encode())
                except OSError:
                    pass

    # -- fault injection and inspection ---------------------------------------------------------------
    def command(self, line: str) -> str:
        """Run one control line in-process (thread-safe); returns the answer line."""
        with self._lock:
            answer = self._command(line)
        self._wake()
        return answer

    def _command(self, line: str) -> str:
        words = line.split()
        if not words:
            return "error empty command"
        cmd, args = words[0], words[1:]
        now = time.monotonic()
        try:
            if cmd == "status":
                return "ok " + json.dumps(self.status())
            if cmd == "clear":
                self.faults.clear()
                return "ok"
            if cmd == "help":
                names = [fl.name for fl in dataclasses.fields(Faults)]
                return ("ok commands: status, clear, help, disturbance N, set_position M, plant_lead 0|1, "
                        + ", ".join(f"{n} VALUE" for n in names))
            if cmd == "disturbance":
                self._sync(now)
                self.plant.disturbance_force_n = float(args[0])
                return "ok"
            if cmd == "set_position":
                self._sync(now)
                self.plant.reset_state(float(args[0]))
                return "ok"
            if cmd == "plant_lead":
                if len(args) != 1 or args[0] not in ("0", "1"):
                    return "error plant_lead takes 0 or 1"
                self.plant_lead = args[0] == "1"
                return "ok"
            fieldmap = {fl.name: fl for fl in dataclasses.fields(Faults)}
            if cmd in fieldmap:
                if len(args) != 1:
                    return f"error {cmd} takes one value"
                default = fieldmap[cmd].default
                raw = args[0]
                if isinstance(default, bool):
                    value: Any = raw.lower() in ("1", "true", "on", "yes")
                elif isinstance(default, int):
                    value = int(raw, 0)
                else:
                    value = float(raw)
                setattr(self.faults, cmd, value)
                self.drive.on_time(now)       # an injected amplifier fault takes effect now
                return "ok"
            return f"error unknown command {cmd!r}; try 'help'"
        except (ValueError, IndexError) as exc:
            return f"error {cmd}: {exc}"

    def status(self) -> dict[str, Any]:
        with self._lock:
            self._sync(time.monotonic())
            p, d = self.plant, self.drive
            return {
                "position_m": p.position_m, "velocity_m_per_s": p.velocity_m_per_s,
                "applied_current_a": p.applied_current_a, "time_s": p.time_s,
                "drive_state": d.state, "statusword": d.statusword(), "nmt_state": d.nmt_state,
                "fault_code": d.fault_code, "rpdo_count": d.rpdo_count, "tpdo_count": d.tpdo_count,
                "sync_count": d.sync_count, "bootups": d.bootups, "sdo_downloads": d.sdo_downloads,
                "nmt_commands": d.nmt_commands, "emcy_sent": list(d.emcy_sent),
                "watchdog_trips": [list(t) for t in d.watchdog_trips], "monotonic_s": time.monotonic(),
                "last_rpdo_s": d.last_rpdo_s, "last_master_heartbeat_s": d.last_master_hb_s,
                "last_rpdo_controlword": d.last_rpdo_cw, "last_rpdo_current_a": d.last_rpdo_target_a,
                "mode": d.value(0x6060), "heartbeat_ms": d.value(0x1017),
                "rpdo_event_timer_ms": d.rpdo.event_timer_ms, "heartbeat_consumer": d.value(0x1016, 1),
                "abort_connection_option": d.value(0x6007),
                "triggers": self.board.triggers, "frames_sent": self.board.frames_sent,
                "can_clients": len(self._can_clients), "faults": dataclasses.asdict(self.faults),
            }

    def endpoints(self) -> dict[str, Any]:
        return {"pty": self.pty_path, "pty_link": self.pty_link,
                "serial_tcp": f"socket://{self.cfg.serial_tcp_host}:{self.serial_tcp_port}"
                if self._serial_srv is not None else "",
                "can": f"socketcand {self.cfg.can_host}:{self.can_port} channel {self.cfg.can_channel}",
                "control": f"{self.cfg.control_host}:{self.control_port}"}

    # -- loop ---------------------------------------------------------------------------------------------
    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def _apply_rt_priority(self) -> None:
        prio = self.cfg.rt_priority
        if prio <= 0:
            self.rt_applied = "normal scheduling"
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))  # this thread only (Linux)
            self.rt_applied = f"SCHED_FIFO {prio}"
        except (OSError, AttributeError) as exc:
            self.rt_applied = f"SCHED_FIFO {prio} refused: {exc}"

    def run(self) -> None:
        self._apply_rt_priority()
        self._running = True
        sel = self._sel
        drive = self.drive
        stalled = False
        while self._running:
            with self._lock:
                if self.faults.can_server_stall != stalled:     # a hung gateway: stop reading
                    stalled = not stalled
                    for c in self._can_clients:
                        try:
                            if stalled:
                                sel.unregister(c.sock)
                            else:
                                sel.register(c.sock, selectors.EVENT_READ, c)
                        except (KeyError, ValueError):
                            pass      # connected while stalled (read from the start), or gone
                now = time.monotonic()
                due = drive.next_event_s()
                if self._timers:
                    due = min(due, self._timers[0][0])
            timeout = max(0.0, min(due - now, 0.05))
            events = sel.select(timeout)
            with self._lock:
                # the interferometer first: the driver triggers it before it sends RPDO1 +
                # SYNC, and the frame's latency is what its short timeout watches
                serial_heard = False
                for key, _ in events:
                    if key.data == "serial":
                        serial_heard = True
                        self._handle(key)
                for key, _ in events:
                    if key.data != "serial":
                        if not serial_heard:
                            serial_heard = True
                            for fd in select.select(self._serial_fds, (), (), 0)[0]:
                                # the trigger was written before the CAN frames but is heard
                                # after them: answer it first (the TPDO's deadline is longer)
                                self._handle(sel.get_key(fd))
                        self._handle(key)
                now = time.monotonic()
                while self._timers and self._timers[0][0] <= now:
                    _, _, fn = heapq.heappop(self._timers)
                    fn()
                if drive.watchdog_due(now):
                    # this process may have been descheduled: hear what is already on the
                    # wire before the watchdog trips (a real drive's receiver never sleeps)
                    for key, _ in sel.select(0):
                        self._handle(key)
                    now = time.monotonic()
                drive.on_time(now)
                self._sync(self._plant_lead(now))

    def alive(self) -> bool:
        """The loop thread runs (False once it ended on an exception or was stopped)."""
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> "Emulator":
        self._thread = threading.Thread(target=self.run, name="nctf-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._running = False
        self._wake()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
            self._thread = None

    def close(self) -> None:
        self.stop()
        for c in list(self._can_clients):
            self._drop_can_client(c)
        for s in list(self._ctl_clients):
            s.close()
        self._ctl_clients.clear()
        self._drop_serial_conn()
        for s in (self._can_srv, self._ctl_srv, self._serial_srv):
            if s is not None:
                s.close()
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._sel.close()
        if self.pty_link:
            try:
                if os.path.islink(self.pty_link):
                    os.unlink(self.pty_link)
            except OSError:
                pass

    def __enter__(self) -> "Emulator":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()


class EmulatorControl:
    """Client of the fault-injection line protocol (from another process)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 29537, timeout_s: float = 2.0) -> None:
        self.sock = socket.create_connection((host, port), timeout=timeout_s)
        self._buf = b""

    def __call__(self, line: str) -> str:
        self.sock.sendall(line.strip().encode() + b"\n")
        while b"\n" not in self._buf:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("emulator closed the control connection")
            self._buf += chunk
        answer, self._buf = self._buf.split(b"\n", 1)
        return answer.decode()

    def close(self) -> None:
        self.sock.close()
