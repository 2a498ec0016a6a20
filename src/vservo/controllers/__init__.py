"""Controller registry: every controller by name (docs/conventions.md)."""

from __future__ import annotations

import importlib
from typing import Any

from ..errors import ParameterError
from .base import Controller, Param, StepInfo, TwistController

_REGISTRY: dict[str, type[Controller]] = {}
# Modules that register controllers; optional ones may be absent or lack a dependency.
_MODULES = ("ibvs", "partitioned", "pbvs", "qp", "mpc")
_loaded = False


def register(cls: type[Controller]) -> type[Controller]:
    """Class decorator: make a controller available by its ``name``."""
    _REGISTRY[cls.name] = cls
    return cls


def _load() -> None:
    global _loaded
    if _loaded:
        return
    _loaded = True
    for mod in _MODULES:
        try:
            importlib.import_module(f"{__name__}.{mod}")
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{mod}":
                raise


def available_controllers() -> dict[str, type[Controller]]:
    """Registered controllers by name, in registration order."""
    _load()
    return dict(_REGISTRY)


def make_controller(name: str, **params: Any) -> Controller:
    """A controller by name with parameters (unknown names and keys raise ParameterError)."""
    regs = available_controllers()
    if name not in regs:
        raise ParameterError(name, None, f"unknown controller (available: {', '.join(regs)})")
    return regs[name](**params)


__all__ = ["Controller", "Param", "StepInfo", "TwistController", "available_controllers", "make_controller",
           "register"]
