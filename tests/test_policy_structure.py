"""The robot's controller structure as data in the model card: the wheelbot's deployed LQR plus the
networks' bounded residual, evaluated alike by numpy, torch, ONNX and C; trained on residual
labels; run at the card's 6 ms period by the simulated robot."""

from __future__ import annotations

import ctypes
import subprocess
from pathlib import Path

import numpy as np
import pytest

from workers.export_c import export_c
from workers.model_card import ModelCard, ModelError, Network, Normalisation, card_from_json
from workers.policy import AmpcPolicy, feedback_input, in_structure, structured_input
from workers.robot_sim import SimulatedRobot
from workers.structures import AmpcStructure, LqrResidualStructure
from workers.systems import get_system
from workers.systems.defaults import NetworkSettings
from workers.systems.wheelbot import CONTROL_PERIOD, DEPLOYED_K_PITCH, DEPLOYED_K_ROLL, DEPLOYED_STRUCTURE
from workers.training import TrainingData, TrainingSettings, train
from workers.training.networks import card_network, mlp, torch_policy
from workers.training.structure import action_labels, system_card


@pytest.fixture(scope="module")
def wheelbot():
    return get_system("wheelbot")


def _residual_card(wheelbot, zero: bool = False) -> ModelCard:
    """A wheelbot card of the robot's structure around small random networks whose residual
    (0.3 N·m × O(1) outputs, plus G̃ Δθ of up to ~0.1 N·m) lies inside and outside the 0.1 N·m
    clip; ``zero``: networks that output exactly 0 (the deployed LQR alone)."""
    import torch

    torch.manual_seed(4)
    rng = np.random.default_rng(1)
    nt = wheelbot.n_theta
    nets = []
    for n_out, hidden in ((2, (16, 16)), (2 * nt, (16,))):
        net = card_network(mlp(10, n_out, NetworkSettings(hidden, "relu-tanh", skip=True)), "relu-tanh")
        last, skip = net.weights[-1], rng.normal(size=(n_out, 10)) * 0.3
        if zero:
            last, skip = 0 * last, 0 * skip
        nets.append(Network(net.activation, (*net.weights[:-1], last), (*net.biases[:-1], 0 * net.biases[-1]), skip))
    norm = Normalisation(
        np.zeros(10),
        np.array([1.0, 0.3, 0.3, 1.0, 1.5, 1.5, 3.0, 10.0, 20.0, 150.0]),
        np.zeros(2),
        np.full(2, 0.3),
        np.zeros(2 * nt),
        np.tile(0.1 / (nt * wheelbot.theta_bound), 2),
    )
    return system_card(wheelbot, CONTROL_PERIOD, norm, *nets, structure=DEPLOYED_STRUCTURE)


def _states_and_thetas(wheelbot, n: int = 400, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Random states over the sampling region with roll and pitch up to ±1.1 rad (a third of
    them beyond the 0.8 rad cut-off) and fast wheels (the LQR saturates), random θ in the bounds."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array(wheelbot.default_region.lower), np.array(wheelbot.default_region.upper)
    states = rng.uniform(3 * lo, 3 * hi, size=(n, 10))
    states[:, 1:3] = rng.uniform(-1.1, 1.1, size=(n, 2))
    nom, bound = wheelbot.theta_nominal, wheelbot.theta_bound
    return states, rng.uniform(nom - bound, nom + bound, size=(n, nom.size))


def test_the_wheelbot_declares_its_robots_controller_and_the_card_carries_it(wheelbot):
    assert get_system("cartpole").policy_structure == AmpcStructure() and get_system("cartpole").policy_dt is None
    structure = wheelbot.policy_structure
    assert isinstance(structure, LqrResidualStructure) and wheelbot.policy_dt == 0.006
    assert structure.residual_limit == (0.1, 0.1) and structure.cutoff_states == (1, 2)
    assert structure.cutoff_angle == 0.8 and wheelbot.u_max == (0.35, 0.35)
    x = np.random.default_rng(2).normal(size=10) * 0.05
    # τ_W = 0.4 θ + 0.04 θ̇ + 0.004 q_W + 0.003 ω_W, τ_R = 1.3 φ + 0.16 φ̇ + 8e-5 q_R + 4e-4 ω_R (§5.2)
    expected = [-DEPLOYED_K_PITCH @ x[[2, 5, 6, 8]], -DEPLOYED_K_ROLL @ x[[1, 4, 7, 9]]]
    np.testing.assert_allclose(feedback_input(structure, x, 2), expected, rtol=1e-14)
    card = _residual_card(wheelbot)
    doc = card.to_json()
    assert doc["format_version"] == 2 and doc["structure"]["kind"] == "lqr_residual"
    assert doc["structure"]["feedback"][1] == {"states": [1, 4, 7, 9], "gains": DEPLOYED_K_ROLL.tolist()}
    again = card_from_json(doc)
    assert again.structure == structure and again.control_dt == 0.006 and again.to_json() == doc


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"feedback": [{"states": [2], "gains": [0.4]}]}, "structure.feedback: needs one feedback per input"),
        ({"feedback": [{"states": [2, 5], "gains": [0.4]}, {"states": [1], "gains": [1.3]}]}, r"feedback\[0\]"),
        ({"residual_limit": [0.1, -0.1]}, "structure.residual_limit: needs 2 positive values"),
        ({"cutoff_states": [12]}, "structure.cutoff_states"),
        ({"cutoff_angle": 0.0}, "structure.cutoff_angle: must be positive"),
    ],
)
def test_an_inconsistent_structure_is_a_model_error_naming_the_field(wheelbot, change, message):
    doc = _residual_card(wheelbot).to_json()
    doc["structure"] |= change
    with pytest.raises(ModelError, match=message):
        card_from_json(doc)


def test_numpy_torch_onnx_and_c_evaluate_the_same_structure(wheelbot, tmp_path: Path):
    import onnxruntime as ort
    import torch

    from services.model_store import export_onnx

    card = _residual_card(wheelbot)
    states, thetas = _states_and_thetas(wheelbot)
    pol = AmpcPolicy(card)
    # every branch of the law is exercised: residuals inside and beyond ±0.1, totals inside and
    # beyond ±0.35, states beyond the cut-off (where u = 0)
    raw = pol.nominal_action(states) + np.einsum("bij,bj->bi", pol.sensitivity(states), thetas - pol.theta_nominal)
    total = feedback_input(card.structure, states, 2) + np.clip(raw, -0.1, 0.1)
    cut = np.any(np.abs(states[:, 1:3]) > 0.8, axis=1)
    assert 0.1 < np.mean(np.abs(raw) > 0.1) < 0.9 and 0.1 < np.mean(np.abs(total[~cut]) > 0.35) < 0.9
    assert 0.1 < np.mean(cut) < 0.9
    got = np.array([pol(s, t) for s, t in zip(states, thetas, strict=True)])
    np.testing.assert_allclose(pol(states[:5], thetas[0]), [pol(s, thetas[0]) for s in states[:5]], atol=1e-15)
    assert np.all(got[cut] == 0) and np.all(np.abs(got) <= 0.35)
    np.testing.assert_allclose(got[~cut], np.clip(total[~cut], -0.35, 0.35), atol=1e-12)

    ref = torch_policy(card)(torch.from_numpy(states), torch.from_numpy(thetas)).detach().numpy()
    np.testing.assert_allclose(got, ref, atol=1e-6)
    export_onnx(card, tmp_path / "m.onnx")
    onnx = ort.InferenceSession(str(tmp_path / "m.onnx")).run(None, {"state": states, "theta": thetas})[0]
    np.testing.assert_allclose(onnx, ref, atol=1e-6)

    header, source = export_c(card)
    assert "-K s + clip(U(s)" in header
    (tmp_path / "paampc_policy.h").write_text(header)
    (tmp_path / "paampc_policy.c").write_text(source)
    lib = tmp_path / "libpolicy.so"
    flags = ["-std=c99", "-O2", "-Wall", "-Werror", "-pedantic", "-shared", "-fPIC"]
    subprocess.run(["gcc", *flags, str(tmp_path / "paampc_policy.c"), "-o", str(lib), "-lm"], check=True)
    c = ctypes.CDLL(str(lib))
    dbl = ctypes.POINTER(ctypes.c_double)
    c.paampc_policy.argtypes = [dbl, dbl, dbl]
    out = np.zeros(2)
    c_u = []
    for s, t in zip(states, thetas, strict=True):
        s, t = np.ascontiguousarray(s), np.ascontiguousarray(t)
        c.paampc_policy(s.ctypes.data_as(dbl), t.ctypes.data_as(dbl), out.ctypes.data_as(dbl))
        c_u.append(out.copy())
    np.testing.assert_allclose(c_u, ref, atol=1e-6)


def test_training_learns_the_residual_around_the_deployed_lqr(wheelbot):
    rng = np.random.default_rng(3)
    region = wheelbot.default_region
    states = np.array([region.sample(rng) for _ in range(80)])
    # an expert that is the deployed LQR plus a smooth correction of the yaw error, and, like the
    # OCP, ignores the reaction-wheel angle q_R (a free state) that the LQR feeds back
    residual = np.stack([0.05 * np.tanh(states[:, 0]), -0.03 * np.tanh(states[:, 0])], axis=1)
    no_q_r = states.copy()
    no_q_r[:, list(wheelbot.free_states)] = 0.0
    u0 = feedback_input(DEPLOYED_STRUCTURE, no_q_r, 2) + residual
    g0 = rng.normal(size=(80, 2, wheelbot.n_theta))
    np.testing.assert_allclose(
        action_labels(DEPLOYED_STRUCTURE, states, u0, wheelbot.free_states), residual, atol=1e-15
    )
    np.testing.assert_allclose(action_labels(DEPLOYED_STRUCTURE, no_q_r, u0), residual, atol=1e-15)
    np.testing.assert_array_equal(action_labels(AmpcStructure(), states, u0), u0)
    data = TrainingData(states, u0, g0, {"system": "wheelbot", "dt": 0.02}, 80)
    small = TrainingSettings(
        action_hidden=[16],
        sensitivity_hidden=[8],
        activation="tanh",
        action_lr=3e-3,
        sensitivity_lr=3e-3,
        linear_skip=False,
        epochs=60,
        patience=60,
        augment=False,
    )
    model = train(data, small)
    card = model.card
    assert card.structure == DEPLOYED_STRUCTURE and card.control_dt == 0.006
    assert card.settings["structure"] == "system"
    val = np.random.default_rng(small.seed).permutation(80)[:8]  # the held-out split of train()
    rmse = np.sqrt(np.mean((AmpcPolicy(card).nominal_action(states[val]) - residual[val]) ** 2))
    assert card.metrics["rmse_u"] == pytest.approx(rmse, rel=1e-9)
    # the networks do not see the free state: a reaction wheel spun 1000 rad further changes nothing
    spun = states.copy()
    spun[:, list(wheelbot.free_states)] += 1000.0
    pol = AmpcPolicy(card)
    np.testing.assert_allclose(pol.nominal_action(spun), pol.nominal_action(states), atol=1e-9)
    np.testing.assert_allclose(pol.sensitivity(spun), pol.sensitivity(states), atol=1e-9)
    # the residual is small: measured against it, not against u0 (ten times its spread)
    assert card.metrics["rmse_u"] < 0.5 * residual.std()
    plain = train(data, small.model_copy(update={"structure": "ampc"})).card
    assert plain.structure == AmpcStructure() and plain.control_dt == 0.02
    assert plain.settings["structure"] == "ampc"


def test_the_deployed_lqr_alone_balances_the_task_at_the_cards_6_ms(wheelbot):
    """Zero networks: the card is the robot's LQR. From 0.05 rad of roll and pitch it holds the
    nominal plant upright through the 22 s task at 6 ms, every input the deployed feedback of the state it saw."""
    card = _residual_card(wheelbot, zero=True)
    robot = SimulatedRobot(AmpcPolicy(card), instance_seed=None, duration_s=8.0)
    assert robot.plant.control_dt == 0.006
    x0 = np.zeros(10)
    x0[1:3] = 0.05
    ep = robot.task.run(robot.plant, lambda s: robot.policy(s, None), x0)
    assert len(ep.states) == round(22.0 / 0.006) + 1 and not ep.stopped  # the whole task
    seen = ep.states[:-1] - ep.references[:-1]
    np.testing.assert_allclose(ep.inputs, [wheelbot.deployed_lqr_input(s) for s in seen], atol=1e-15)
    assert np.max(np.abs(ep.states[:, 1:3])) < 0.06 and np.max(np.abs(ep.states[-200:, 1:3])) < 0.005
    assert not robot.run(wheelbot.theta_nominal).crashed


def test_an_expert_in_the_structure_is_applied_as_the_robot_applies_its_networks_correction(wheelbot):
    """in_structure: the expert's whole input becomes the correction around the deployed LQR,
    clipped to ±0.1 N·m, then to the torque bounds, and 0 past the cut-off; the networks' own
    path (AmpcPolicy) applies the same function to their output."""
    rng = np.random.default_rng(3)
    states = rng.uniform(-0.3, 0.3, size=(64, wheelbot.nx))
    states[0, 1] = 0.9  # past the 0.8 rad cut-off
    lo, hi = np.asarray(wheelbot.u_min), np.asarray(wheelbot.u_max)
    offsets = rng.uniform(-0.3, 0.3, size=(64, 2))
    fb = feedback_input(DEPLOYED_STRUCTURE, states, 2)
    for s, off, f in zip(states, offsets, fb, strict=True):
        u = in_structure(lambda x, o=off: feedback_input(DEPLOYED_STRUCTURE, x, 2) + o, DEPLOYED_STRUCTURE, lo, hi)(s)
        want = 0.0 if abs(s[1]) > 0.8 else np.clip(f + np.clip(off, -0.1, 0.1), lo, hi)
        np.testing.assert_allclose(u, want, atol=1e-12)
        np.testing.assert_allclose(structured_input(DEPLOYED_STRUCTURE, s, off, lo, hi), want, atol=1e-12)
    # the plain AMPC structure is the expert's input, clipped to the bounds
    plain = in_structure(lambda x: np.array([0.5, -0.05]), AmpcStructure(), lo, hi)(states[1])
    np.testing.assert_allclose(plain, np.clip([0.5, -0.05], lo, hi))
