"""Backends by name (python-can's BACKENDS pattern): imported only when asked for."""

from __future__ import annotations

import importlib
from typing import Any

from hal.errors import ConfigError
from hal.interfaces import Axis

#: name -> (module, factory). A factory takes the backend's config section (a dict
#: already validated by the deployment config) and returns an unconfigured Axis.
BACKENDS: dict[str, tuple[str, str]] = {
    "sim": ("sim_backend.axis", "make_sim_axis"),
    "hw": ("drivers.axis", "make_hw_axis"),
}


def make_axis(name: str, section: dict[str, Any] | None = None, **kwargs: Any) -> Axis:
    """Build the backend `name`. An unknown name lists the known ones."""
    if name not in BACKENDS:
        known = ", ".join(sorted(BACKENDS))
        raise ConfigError(f"unknown HAL backend {name!r}; known backends: {known}")
    module_name, factory_name = BACKENDS[name]
    module = importlib.import_module(module_name)
    factory = getattr(module, factory_name)
    return factory(section or {}, **kwargs)
