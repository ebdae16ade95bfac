"""Backends by name, imported on first use (like `can.interfaces.BACKENDS`)."""

from __future__ import annotations

import importlib
from typing import Any

from hwio.base import BikeIO

BACKENDS: dict[str, tuple[str, str]] = {
    "sim": ("hwio.sim", "SimBike"),
    "can": ("hwio.can_backend", "CanBike"),
}


def open_backend(name: str, **options: Any) -> BikeIO:
    """Construct the backend registered as `name` with its options."""
    try:
        module_name, class_name = BACKENDS[name]
    except KeyError:
        raise ValueError(f"unknown backend {name!r}; known: {sorted(BACKENDS)}") from None
    cls = getattr(importlib.import_module(module_name), class_name)
    return cls(**options)
