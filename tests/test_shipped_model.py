"""The cartpole policy shipped in models/cartpole works in closed loop and its artifacts agree."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from api.client import load_policy
from workers.plant import Plant
from workers.systems import get_system
from workers.systems.cartpole import episode_reward

MODEL = Path(__file__).resolve().parents[1] / "models" / "cartpole"


@pytest.fixture(scope="module")
def policy():
    return load_policy(MODEL)


def test_shipped_model_swings_up_from_hanging_on_the_nominal_plant(policy):
    system = get_system("cartpole")
    task = system.task()  # 20 s from hanging; success: upright over the last 5 s, on the track
    ep = task.run(Plant(system, control_dt=policy.card.control_dt), policy)
    assert task.succeeded(ep)
    assert episode_reward(ep.states) > 0.6


def test_shipped_model_adapts_to_a_heavier_cart(policy):
    """A plant with M + 0.3 kg: the policy told the true M does at least as well as at θ_nom."""
    system = get_system("cartpole")
    theta = system.theta_nominal.copy()
    theta[1] += 0.3
    plant = Plant(system, theta, control_dt=policy.card.control_dt)
    task = system.task()
    assert task.succeeded(task.run(plant, lambda s: policy(s, theta)))


def test_shipped_artifacts_agree(policy):
    import onnxruntime as ort

    rng = np.random.default_rng(0)
    states = rng.uniform([-0.35, -np.pi, -1.2, -10], [0.35, np.pi, 1.2, 10], size=(50, 4))
    thetas = np.tile(policy.theta_nominal, (50, 1))
    ref = np.array([policy(s, t) for s, t in zip(states, thetas, strict=True)])
    got = ort.InferenceSession(str(MODEL / "model.onnx")).run(None, {"state": states, "theta": thetas})[0]
    np.testing.assert_allclose(got, ref, atol=1e-9)
    assert policy.card.validation["nominal_hanging"]["success_rate"] == 1.0
    assert (MODEL / "paampc_policy.c").exists() and (MODEL / "paampc_policy.h").exists()
