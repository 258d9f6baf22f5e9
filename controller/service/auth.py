"""Who may talk to the service, and what they may do (docs/deploy.md, "Network access";
docs/protocol.md, "Roles and control"). Used by the front-end only: the core talks to
nobody but the front-end.

- **Loopback or authenticated.** Without `[auth] server_key` the front-end binds only
  loopback addresses and ipc paths (controller.deploy_config.check_endpoints); every client is the principal
  `local` with the role `[auth] local_role`. With it, every client-facing socket is a
  CURVE server (ZMTP CURVE, RFC 26) whose handshakes are decided by ZAP (RFC 27, pyzmq's
  `ThreadAuthenticator`) against the allow-list: an unknown or revoked key gets no
  connection at all, so neither commands nor telemetry.
- **Keys** are standard zmq certificates (`zmq.auth.create_certificates`: NAME.key holds
  the public key, NAME.key_secret both, mode 0600). The allow-list is a TOML file:

      [clients.alice]                 # the name in the audit log
      role = "operator"               # or "observer"
      public_key = "alice.key"        # a certificate file (relative to this file) or the z85 key
      revoked = false                 # optional; true: refused as if absent

- **Roles.** observer: ping, status, estop (telemetry too); operator: also acquire /
  release control and every command that moves or changes the stage (`ROLE_COMMANDS`).
- **Control** (`Control`): one principal at a time holds it, renewed by each of its
  requests; it lapses `lease_s` after the last one.
"""

from __future__ import annotations

import os
import stat
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator
from zmq.utils import z85

from hal.errors import ConfigError

OBSERVER = "observer"
OPERATOR = "operator"
ROLES = (OBSERVER, OPERATOR)
LOCAL = "local"             # the principal of every client when there are no keys
ZAP_DOMAIN = "nctf"

QUERIES = frozenset({"ping", "status"})
CONTROL = frozenset({"acquire", "release"})
ANYONE = QUERIES | {"estop"}                     # estop: every authenticated client
#: commands an observer may send; an operator may send everything
ROLE_COMMANDS = {OBSERVER: ANYONE, OPERATOR: None}
#: commands that need control when control is enforced (everything but queries, estop, control)
NEEDS_CONTROL_EXCEPT = ANYONE | CONTROL


# -- keys ---------------------------------------------------------------------------------------
def _check_secret_mode(path: Path) -> None:
    mode = path.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError(f"{path}: a secret key readable by others (mode {stat.S_IMODE(mode):o}); chmod 600 {path}")


def load_secret(path: str | Path) -> tuple[bytes, bytes]:
    """(public, secret) z85 keys of a .key_secret certificate; refuses a file others can read."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such key file (nctf keys new NAME writes NAME.key and NAME.key_secret)")
    _check_secret_mode(path)
    try:
        public, secret = zmq.auth.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: not a zmq certificate: {exc}") from None
    if secret is None:
        raise ConfigError(f"{path}: holds no secret-key (give the NAME.key_secret file, not NAME.key)")
    return public, secret


def load_public(path: str | Path) -> bytes:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such key file")
    try:
        public, _ = zmq.auth.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: not a zmq certificate: {exc}") from None
    return public


def new_key_pair(directory: str | Path, name: str) -> tuple[Path, Path]:
    """NAME.key (public) and NAME.key_secret (mode 0600) in `directory` (made 0700 if new)."""
    if not name or "/" in name or name.startswith("."):
        raise ConfigError(f"key name {name!r}: use letters, digits, '-' and '_'")
    d = Path(directory)
    if not d.exists():
        d.mkdir(parents=True, mode=0o700)
    pub, sec = Path(d, f"{name}.key"), Path(d, f"{name}.key_secret")
    for p in (pub, sec):
        if p.exists():
            raise ConfigError(f"{p} exists; a key is never overwritten (remove it first, and revoke it)")
    old = os.umask(0o077)                              # the secret file is born 0600
    try:
        public_file, secret_file = zmq.auth.create_certificates(d, name, metadata={"name": name})
    finally:
        os.umask(old)
    os.chmod(public_file, 0o644)
    os.chmod(secret_file, 0o600)
    return Path(public_file), Path(secret_file)


def _z85_key(value: str, where: str) -> bytes:
    raw = value.encode("ascii", "replace")
    try:
        if len(raw) == 40 and len(z85.decode(raw)) == 32:
            return raw
    except (ValueError, KeyError, TypeError):
        pass
    raise ConfigError(f"{where}: not a certificate file nor a 40-character z85 public key")


@dataclass(frozen=True)
class Principal:
    name: str
    role: str
    public_key: bytes = b""            # z85; b"" for LOCAL


def load_allow_list(path: str | Path) -> dict[bytes, Principal]:
    """The allow-list file -> {z85 public key: Principal} (revoked entries left out)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such allow-list file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not TOML: {exc}") from None
    extra = sorted(set(data) - {"clients"})
    if extra:
        raise ConfigError(f"{path}: unknown table [{extra[0]}]; the allow-list has only [clients.NAME] tables")
    out: dict[bytes, Principal] = {}
    for name, entry in (data.get("clients") or {}).items():
        where = f"{path} [clients.{name}]"
        if not isinstance(entry, dict):
            raise ConfigError(f"{where}: must be a table with role and public_key")
        unknown = sorted(set(entry) - {"role", "public_key", "revoked"})
        if unknown:
            raise ConfigError(f"{where}: unknown key {unknown[0]!r}; keys: role, public_key, revoked")
        role = entry.get("role")
        if role not in ROLES:
            raise ConfigError(f"{where}: key 'role' must be one of {list(ROLES)}, got {role!r}")
        pk = entry.get("public_key")
        if not isinstance(pk, str) or not pk:
            raise ConfigError(f"{where}: key 'public_key' (a certificate file or a z85 key) is missing")
        revoked = entry.get("revoked", False)
        if not isinstance(revoked, bool):
            raise ConfigError(f"{where}: key 'revoked' must be true or false")
        candidate = Path(pk) if Path(pk).is_absolute() else path.parent / pk
        key = load_public(candidate) if (candidate.suffix == ".key" or candidate.exists()) else _z85_key(pk, where)
        if revoked:
            continue
        if key in out:
            raise ConfigError(f"{where}: the same public key as [clients.{out[key].name}]")
        out[key] = Principal(name, role, key)
    return out


# -- ZAP ----------------------------------------------------------------------------------------
class _AllowList:
    """pyzmq's credentials provider: a key is let in iff it is on the allow-list now."""

    def __init__(self) -> None:
        self.keys: dict[bytes, Principal] = {}

    def callback(self, domain: str, key: bytes) -> bool:     # noqa: ARG002 - one domain
        return key in self.keys


class _Authenticator(ThreadAuthenticator):
    def __init__(self, ctx: zmq.Context, allow: _AllowList) -> None:
        super().__init__(ctx)
        self._allow = allow

    def curve_user_id(self, client_public_key: bytes) -> str:
        """The ZAP User-Id of a connection: the allow-list name (frames carry it)."""
        p = self._allow.keys.get(z85.encode(client_public_key))
        return p.name if p is not None else ""


class Auth:
    """The front-end's authentication: server keys, the allow-list, the ZAP thread.

    `secure(socket)` makes a socket a CURVE server in the ZAP domain; `principal(frame)`
    says who sent a received frame (its ZAP User-Id), or None if that name is no
    longer allowed (revoked since the connection was made)."""

    def __init__(self, server_key: str | Path = "", clients: str | Path = "", local_role: str = OPERATOR) -> None:
        self.server_key_path = str(server_key)
        self.clients_path = str(clients)
        self.local = Principal(LOCAL, local_role)
        self.allow = _AllowList()
        self.by_name: dict[str, Principal] = {}
        self.public = self.secret = b""
        self.zap: _Authenticator | None = None
        if self.keyed:
            if not self.clients_path:
                raise ConfigError("[auth] server_key needs [auth] clients (the allow-list file)")
            self.reload()

    @property
    def keyed(self) -> bool:
        return bool(self.server_key_path)

    def reload(self) -> tuple[set[str], set[str]]:
        """Read the keys again (SIGHUP). Returns (names added or changed, names removed or
        changed): a removed or changed name must lose its open connections."""
        if not self.keyed:
            return set(), set()
        public, secret = load_secret(self.server_key_path)
        keys = load_allow_list(self.clients_path)
        old = {p.name: p for p in self.allow.keys.values()}
        new = {p.name: p for p in keys.values()}
        gone = {n for n, p in old.items() if new.get(n) != p}
        added = {n for n, p in new.items() if old.get(n) != p}
        if (public, secret) != (self.public, self.secret) and self.public:
            gone |= set(old)                              # a new server key: everyone reconnects
        self.public, self.secret = public, secret
        self.allow.keys = keys
        self.by_name = new
        return added, gone

    def start(self, ctx: zmq.Context) -> None:
        if self.keyed and self.zap is None:
            self.zap = _Authenticator(ctx, self.allow)
            self.zap.start()
            self.zap.configure_curve_callback(ZAP_DOMAIN, credentials_provider=self.allow)

    def stop(self) -> None:
        if self.zap is not None:
            self.zap.stop()
            self.zap = None

    def secure(self, sock: zmq.Socket) -> None:
        if self.keyed:
            sock.setsockopt(zmq.ZAP_DOMAIN, ZAP_DOMAIN.encode())
            sock.curve_secretkey = self.secret
            sock.curve_publickey = self.public
            sock.curve_server = True

    def principal(self, frame: Any) -> Principal | None:
        """Who sent this frame (a zmq.Frame received with copy=False)."""
        if not self.keyed:
            return self.local
        try:
            name = frame.get("User-Id")
        except (zmq.ZMQError, AttributeError):
            return None
        return self.by_name.get(name)

    @staticmethod
    def address(frame: Any) -> str:
        try:
            return frame.get("Peer-Address")
        except (zmq.ZMQError, AttributeError):
            return "?"

    def allowed(self, p: Principal, cmd: str) -> bool:
        ok = ROLE_COMMANDS.get(p.role, frozenset())
        return ok is None or cmd in ok


# -- control --------------------------------------------------------------------------------------
class Control:
    """One operator at a time (docs/protocol.md, "Roles and control"). The holder's
    every request renews the lease; `expired(now)` reports a lapse once."""

    def __init__(self, lease_s: float) -> None:
        self.lease_s = float(lease_s)
        self.holder: Principal | None = None
        self.address = ""
        self.since_s = 0.0
        self.seen_s = 0.0

    def holds(self, p: Principal) -> bool:
        return self.holder is not None and self.holder.name == p.name

    def touch(self, p: Principal, now_s: float) -> None:
        if self.holds(p):
            self.seen_s = now_s

    def acquire(self, p: Principal, address: str, now_s: float) -> str:
        """'' (granted, or already held by p) or why not."""
        if self.holder is not None and not self.holds(p):
            left = self.lease_s - (now_s - self.seen_s)
            return (f"control is held by {self.holder.name!r} (since {now_s - self.since_s:.1f} s; "
                    f"it lapses {max(left, 0.0):.1f} s after their last request)")
        if self.holder is None:
            self.holder, self.address, self.since_s = p, address, now_s
        self.seen_s = now_s
        return ""

    def release(self, p: Principal) -> bool:
        if self.holds(p):
            self.holder = None
            return True
        return False

    def drop(self, name: str) -> Principal | None:
        """The holder's key was revoked: control ends now."""
        if self.holder is not None and self.holder.name == name:
            h, self.holder = self.holder, None
            return h
        return None

    def expired(self, now_s: float) -> Principal | None:
        if self.holder is not None and now_s - self.seen_s > self.lease_s:
            h, self.holder = self.holder, None
            return h
        return None

    def describe(self, p: Principal | None, now_s: float) -> dict[str, Any]:
        """The `control` map of `status`: the holder's name only to authenticated clients."""
        out: dict[str, Any] = {"held": self.holder is not None, "lease_s": self.lease_s,
                               "you": bool(p is not None and self.holds(p))}
        if self.holder is not None and p is not None and p.name != LOCAL:
            out["holder"] = self.holder.name
            out["lapses_in_s"] = max(0.0, self.lease_s - (now_s - self.seen_s))
        return out
