"""The bundled configuration files (deployment TOMLs, design/, eds/, controllers.toml),
shipped as package data so that an installed `nctf` finds them without a checkout.
A config argument is a path if that file exists, else the name of a bundled file:
"sim", "sim.toml", "design/sim-default.toml" or the checkout path "config/sim.toml"
(docs/deploy.md "Bundled configs"; `nctf config list` / `nctf config path`)."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from hal.errors import ConfigError


def directory() -> Path:
    """The directory of the bundled files (the checkout's config/ in an editable install)."""
    return Path(str(files(__name__)))


def names() -> list[str]:
    """Every bundled file, relative to directory() (e.g. "sim.toml", "design/sim-default.toml")."""
    root = directory()
    return sorted(str(p.relative_to(root)) for p in root.rglob("*")
                  if p.is_file() and p.suffix in (".toml", ".eds"))


def bundled(name: str) -> Path:
    """The bundled file called `name` ("sim", "sim.toml", "config/sim.toml", "eds/x.eds")."""
    rel = name.removeprefix("./").removeprefix("config/")
    root = directory()
    for cand in (rel, rel + ".toml"):
        p = root / cand
        if p.is_file() and cand != "__init__.py":
            return p
    raise ConfigError(f"{name}: no such config file, and no bundled config of that name "
                      f"(bundled: {', '.join(n.removesuffix('.toml') for n in names())})")


def resolve(arg: str | Path, missing_ok: bool = False) -> Path:
    """A config argument as a file: the path if it exists, else the bundled file of that
    name; neither: ConfigError, or with missing_ok the path as given (for callers that
    fall back to a default of their own)."""
    p = Path(arg)
    if p.is_file():
        return p
    try:
        return bundled(str(arg))
    except ConfigError:
        if missing_ok:
            return p
        raise
