"""Shared fixtures: one local Ray instance per test session, one cartpole OCP per module."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("RAY_DEDUP_LOGS", "0")


@pytest.fixture(scope="session")
def ray_cluster():
    """A real local Ray instance with 2 CPUs, started once for the whole test run."""
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def cartpole():
    from workers.systems import get_system

    return get_system("cartpole")


@pytest.fixture(scope="module")
def cartpole_ocp(cartpole):
    from workers.ocp import ParametricOcp

    return ParametricOcp(cartpole)
