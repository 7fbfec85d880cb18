"""Registry of the systems paampc can synthesise, train and tune."""

from __future__ import annotations

from workers.errors import UnknownSystemError
from workers.systems.base import OcpSettings, Parameter, SamplingRegion, System
from workers.systems.cartpole import Cartpole
from workers.systems.wheelbot import Wheelbot

_SYSTEMS: dict[str, type[System]] = {"cartpole": Cartpole, "wheelbot": Wheelbot}


def system_names() -> list[str]:
    """Names accepted by :func:`get_system`."""
    return sorted(_SYSTEMS)


def get_system(name: str) -> System:
    """A fresh instance of the system called ``name``."""
    try:
        return _SYSTEMS[name]()
    except KeyError:
        raise UnknownSystemError(name, system_names()) from None


__all__ = ["OcpSettings", "Parameter", "SamplingRegion", "System", "get_system", "system_names"]
