"""Backends by name, imported on first use (like `can.interfaces.BACKENDS`).

A name is either registered here ("sim", "can") or a "module:Class" path to any `BikeIO`
(a plug-in backend, or the stand-ins of the tests), imported in the process that opens it —
the loop process, which receives only the name and the options. What a backend is (real
hardware or simulated, its optional parts) is read from its class, `backend_capabilities(name)`,
without opening it: the server decides its policies by it before the loop process starts.
"""

from __future__ import annotations

import functools
import importlib
import logging
from typing import Any

from hwio.base import BackendCapabilities, BikeIO

log = logging.getLogger("powersteer")

BACKENDS: dict[str, tuple[str, str]] = {
    "sim": ("hwio.sim", "SimBike"),
    "can": ("hwio.can_backend", "CanBike"),
}


def backend_class(name: str) -> type[BikeIO]:
    """The class of backend `name` (registered name or "module:Class"); ValueError if unknown."""
    if name in BACKENDS:
        module_name, class_name = BACKENDS[name]
    elif ":" in name:
        module_name, _, class_name = name.partition(":")
    else:
        raise ValueError(f"unknown backend {name!r}; known: {sorted(BACKENDS)} or a 'module:Class' path")
    try:
        cls = getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"backend {name!r} cannot be imported: {exc}") from None
    if not (isinstance(cls, type) and issubclass(cls, BikeIO)):
        raise ValueError(f"backend {name!r} is not a BikeIO")
    return cls


def open_backend(name: str, **options: Any) -> BikeIO:
    """Construct the backend registered as `name` with its options."""
    return backend_class(name)(**options)


@functools.cache
def backend_capabilities(name: str) -> BackendCapabilities:
    """What backend `name` declares (its class's `capabilities`), read without opening it (its
    module is imported; no hardware is touched). A name whose class cannot be resolved in this
    process gets the default declaration — real hardware with nothing optional, the safe
    assumption (logged); opening the backend then says what is wrong."""
    try:
        return backend_class(name).capabilities
    except Exception as exc:  # noqa: BLE001 - whatever fails here, the policy is the hardware one
        log.warning("backend %r: its capabilities cannot be read here (%s); treated as real hardware", name, exc)
        return BackendCapabilities()
