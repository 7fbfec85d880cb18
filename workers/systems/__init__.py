"""Registry of the systems paampc can synthesise, train and tune.

A system is one :class:`System` subclass, registered through the entry-point group
``paampc.systems`` of any installed distribution (paampc's own in its ``pyproject.toml``)::

    [project.entry-points."paampc.systems"]
    pendulum = "my_package.pendulum:Pendulum"

Each one is checked when the registry loads (:func:`check_system`), so a system that lacks
something the pipeline needs fails there, not after a training.

This module is also the whole API a system is written against: its description
(:class:`System` with its parameters, region, OCP settings and soft limits), its episode task
(:class:`EpisodeTask` judging an :class:`Episode` into an :class:`EpisodeOutcome`), its
defaults, and the policy structures around its networks. None of these modules imports the
OCP, the solver or the plant, which all build on the system, so a plugin pulls in no circle.
"""

from __future__ import annotations

from functools import cache
from importlib.metadata import entry_points

import numpy as np

from workers.episode import Episode, EpisodeNoise
from workers.errors import SystemRegistrationError, UnknownSystemError
from workers.policy import feedback_input
from workers.structures import AmpcStructure, LqrResidualStructure, PolicyStructure, StateFeedback
from workers.systems.base import OcpSettings, Parameter, SamplingRegion, SoftStateLimit, SolverOverrides, System
from workers.systems.defaults import (
    BenchmarkSizes,
    CampaignBudget,
    CampaignRecipe,
    CampaignTargets,
    NetworkDefaults,
    NetworkSettings,
    StudyDefaults,
)
from workers.tasks import EpisodeOutcome, EpisodeTask

ENTRY_POINT_GROUP = "paampc.systems"


def check_system(cls: type, name: str) -> None:
    """Raise :class:`SystemRegistrationError` unless ``cls`` is a complete system called ``name``:
    a concrete :class:`System` with names, units, bounds, region, OCP, network, study and
    benchmark settings of consistent sizes, and an episode task that starts inside its states."""
    if not (isinstance(cls, type) and issubclass(cls, System)):
        raise SystemRegistrationError(name, [f"{cls!r} is not a subclass of workers.systems.System"])
    try:
        system = cls()
    except TypeError as exc:  # abstract methods left out
        raise SystemRegistrationError(name, [str(exc)]) from None
    problems: list[str] = []
    typed = {
        "default_region": SamplingRegion,
        "ocp_settings": OcpSettings,
        "networks": NetworkDefaults,
        "study": StudyDefaults,
        "benchmark": BenchmarkSizes,
        "episode_noise": EpisodeNoise,
    }
    for attr, kind in typed.items():
        if not isinstance(getattr(system, attr, None), kind):
            problems.append(f"{attr} must be a {kind.__name__}")
    if getattr(system, "name", None) != name:
        problems.append(f"its name {getattr(system, 'name', None)!r} differs from the entry point's {name!r}")
    sizes = {
        "state_units": ("state_names", len(getattr(system, "state_names", ()))),
        "input_units": ("input_names", len(getattr(system, "input_names", ()))),
        "u_min": ("input_names", len(getattr(system, "input_names", ()))),
        "u_max": ("input_names", len(getattr(system, "input_names", ()))),
    }
    for attr, (of, n) in sizes.items():
        if len(getattr(system, attr, ())) != n or n == 0:
            problems.append(f"{attr} needs one entry per {of} (and at least one)")
    if not getattr(system, "parameters", ()):
        problems.append("parameters: an MPC needs at least one parameter θ")
    if problems:
        raise SystemRegistrationError(name, problems)
    if any(not lo < hi for lo, hi in zip(system.u_min, system.u_max, strict=True)):
        problems.append("u_min must lie below u_max")
    problems += system.episode_noise.check(system.nx, system.nu)
    try:
        system.default_region.validate(system.state_names)
    except Exception as exc:
        problems.append(f"default_region: {exc}")
    task = system.task()
    if not isinstance(task, EpisodeTask):
        problems.append("task() must return a workers.systems.EpisodeTask")
    else:
        start = np.asarray(task.initial_state(), dtype=float)
        if start.shape != (system.nx,):
            problems.append(f"task().initial_state() needs {system.nx} values")
        if not task.duration_s > 0:
            problems.append("task().duration_s must be positive")
    if problems:
        raise SystemRegistrationError(name, problems)


@cache
def _registry() -> dict[str, type[System]]:
    found: dict[str, type[System]] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in found:
            raise SystemRegistrationError(ep.name, [f"registered twice (again by {ep.value})"])
        try:
            cls = ep.load()
        except Exception as exc:  # a plugin that does not import is named, with its error
            raise SystemRegistrationError(ep.name, [f"cannot load {ep.value}: {exc}"]) from exc
        check_system(cls, ep.name)
        found[ep.name] = cls
    return found


def system_names() -> list[str]:
    """Names accepted by :func:`get_system`."""
    return sorted(_registry())


def get_system(name: str) -> System:
    """A fresh instance of the system called ``name``."""
    try:
        return _registry()[name]()
    except KeyError:
        raise UnknownSystemError(name, system_names()) from None


__all__ = [
    "ENTRY_POINT_GROUP",
    "AmpcStructure",
    "BenchmarkSizes",
    "CampaignBudget",
    "CampaignRecipe",
    "CampaignTargets",
    "Episode",
    "EpisodeNoise",
    "EpisodeOutcome",
    "EpisodeTask",
    "LqrResidualStructure",
    "NetworkDefaults",
    "NetworkSettings",
    "OcpSettings",
    "Parameter",
    "PolicyStructure",
    "SamplingRegion",
    "SoftStateLimit",
    "SolverOverrides",
    "StateFeedback",
    "StudyDefaults",
    "System",
    "check_system",
    "feedback_input",
    "get_system",
    "system_names",
]
