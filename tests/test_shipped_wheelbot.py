"""The wheelbot policy shipped in models/wheelbot (a campaign's): the robot's structure, the whole
task on the nominal plant against the expert, the adaptation, and artifacts that agree (ONNX and
the C export)."""

from __future__ import annotations

import ctypes
import subprocess
from pathlib import Path

import numpy as np
import pytest

from api.client import load_policy
from workers.plant import Plant
from workers.structures import LqrResidualStructure
from workers.systems import get_system
from workers.systems.wheelbot import CONTROL_PERIOD, DEPLOYED_STRUCTURE

MODEL = Path(__file__).resolve().parents[1] / "models" / "wheelbot"
EXPERT_REWARD = -0.209
"""R_b of the receding-horizon MPC on the nominal plant through the task (README's table)."""
INSTANCE = 19


@pytest.fixture(scope="module")
def policy():
    return load_policy(MODEL)


def test_it_runs_the_robots_controller(policy):
    card = policy.card
    assert isinstance(card.structure, LqrResidualStructure) and card.structure == DEPLOYED_STRUCTURE
    assert card.control_dt == CONTROL_PERIOD


def test_it_balances_and_turns_through_the_whole_task_on_the_nominal_plant(policy):
    system = get_system("wheelbot")
    task = system.task()
    ep = task.run(Plant(system, control_dt=policy.card.control_dt), lambda s: policy(s, None))
    outcome, metrics = task.outcome(ep), task.metrics(ep)
    assert not outcome.crashed and metrics["upright_s"] >= task.duration_s - 1e-9
    assert outcome.reward >= EXPERT_REWARD - 0.05  # within 0.05 of the expert it imitates
    assert metrics["settled_yaw_error"] < 0.2  # it turns: the LQR alone settles 0.63 rad off


def test_the_stored_validation_covers_100_random_instances(policy):
    validation = policy.card.validation
    assert validation["instances_theta_nominal"]["episodes"] == 100
    assert validation["nominal_upright"]["crash_rate"] == 0.0
    # the adaptation: told the true θ it does better than told θ_nom, and crashes no more often
    told_true, told_nominal = validation["instances_theta_true"], validation["instances_theta_nominal"]
    assert told_true["mean_reward"] > told_nominal["mean_reward"]
    assert told_true["crash_rate"] <= told_nominal["crash_rate"] <= 0.05
    assert told_true["success_rate"] > told_nominal["success_rate"]
    assert policy.card.settings["sensitivity_smoothness"] > 0  # what the whole step needs (docs/wheelbot.md)


def test_told_the_true_theta_it_settles_the_task_where_told_theta_nominal_it_misses_it(policy):
    """Closed loop, the whole task: a random instance (bench seed 0, #19) on which the policy
    told θ_nom stays up but misses the yaw steps (settled 0.15 rad off, R_b −0.48) and told the
    plant's true θ settles them (0.07 rad, R_b −0.18)."""
    system = get_system("wheelbot")
    rng = np.random.default_rng(0)
    theta_true = [system.random_instance(rng) for _ in range(INSTANCE + 1)][INSTANCE]
    plant, task = Plant(system, theta_true, control_dt=policy.card.control_dt), system.task()
    nominal, adapted = task.run(plant, lambda s: policy(s, None)), task.run(plant, lambda s: policy(s, plant.theta))
    assert not task.outcome(nominal).crashed and not task.outcome(adapted).crashed
    assert task.metrics(nominal)["settled_yaw_error"] > 0.1 > task.metrics(adapted)["settled_yaw_error"]
    assert task.outcome(adapted).reward > task.outcome(nominal).reward + 0.1


def test_onnx_and_c_agree_with_numpy(policy, tmp_path):
    import onnxruntime as ort

    rng = np.random.default_rng(0)
    region = get_system("wheelbot").default_region
    states = rng.uniform(region.lower, region.upper, size=(40, 10)) * 0.5
    thetas = policy.theta_nominal + rng.uniform(-1, 1, size=(40, 11)) * np.asarray(policy.card.theta_bound)
    ref = np.array([policy(s, t) for s, t in zip(states, thetas, strict=True)])
    got = ort.InferenceSession(str(MODEL / "model.onnx")).run(None, {"state": states, "theta": thetas})[0]
    np.testing.assert_allclose(got, ref, atol=1e-9)
    lib = tmp_path / "libpolicy.so"
    subprocess.run(["cc", "-O2", "-shared", "-fPIC", str(MODEL / "paampc_policy.c"), "-o", str(lib), "-lm"], check=True)
    c_policy = ctypes.CDLL(str(lib)).paampc_policy
    dbl = ctypes.POINTER(ctypes.c_double)
    c_policy.argtypes = [dbl, dbl, dbl]
    for s, t, r in zip(states, thetas, ref, strict=True):
        out = np.zeros(2)
        c_policy(s.ctypes.data_as(dbl), t.ctypes.data_as(dbl), out.ctypes.data_as(dbl))
        np.testing.assert_allclose(out, r, atol=1e-9)
