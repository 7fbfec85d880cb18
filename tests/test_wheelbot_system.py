"""The Mini Wheelbot model against the reference's numeric self-check, and its parameter data.

Reference values are kept as the strings printed by the published self-check of the model, so
each is compared to within half a unit of its last printed digit: what the printed digits allow.
That is a relative tolerance of at most 5e-11 for M, b and ẋ (11 significant digits) and
of at most 1e-9 for g (10 decimals), the entries printed as short exact numbers (3.8513e-3, 0)
being checked to 1e-15.
"""

from __future__ import annotations

from decimal import Decimal

import casadi as ca
import numpy as np
import pytest

from workers.systems import get_system
from workers.systems.wheelbot import model_terms

X_TEST = np.array([0.1, 0.1, 0.1, 0.2, 0.2, 0.2, 0.1, 0.1, 0.2, 0.2])
U_TEST = np.array([0.05, -0.03])
PRIOR = np.array([0.129, 0.312, 53e-6, 100e-6, 220e-6, 300e-6, 190e-6, 0.032, 0.065, 0.005, 50])

REFERENCE = {
    "prior": {
        "M": [
            ["3.9704251587e-4", "-4.7114813165e-4", "5.0225961683e-4", "1.8602528959e-4", "-9.9334665398e-6"],
            ["-4.7114813165e-4", "6.7786998946e-3", "0", "0", "9.9500416528e-5"],
            ["5.0225961683e-4", "0", "3.8513e-3", "1.1796769384e-3", "0"],
            ["1.8602528959e-4", "0", "1.1796769384e-3", "6.8368e-4", "0"],
            ["-9.9334665398e-6", "9.9500416528e-5", "0", "0", "1.0e-4"],
        ],
        "b": ["1.0022064779e-4", "-5.2520447717e-4", "3.9640152095e-4", "1.3392949403e-4", "-4.3195999780e-6"],
        "g": ["0", "-0.0539678597", "0.0138957728", "-0.05", "0.03"],
        "xdot": [
            "0.2",
            "0.2",
            "0.2",
            "-19.653153259",
            "11.269013874",
            "-53.294984068",
            "0.2",
            "0.2",
            "170.24473097",
            "-313.12175915",
        ],
    },
    "identified": {
        "M": [
            ["5.1113875304e-4", "-4.4937909030e-4", "5.1762930459e-4", "1.7528019242e-4", "-1.0210761236e-5"],
            ["-4.4937909030e-4", "6.5664544544e-3", "0", "0", "1.0227799046e-4"],
            ["5.1762930459e-4", "0", "4.0791249585e-3", "1.1058053182e-3", "0"],
            ["1.7528019242e-4", "0", "1.1058053182e-3", "6.4992135445e-4", "0"],
            ["-1.0210761236e-5", "1.0227799046e-4", "0", "0", "1.0279151991e-4"],
        ],
        "b": ["1.1293236974e-4", "-5.1641733391e-4", "3.9369498675e-4", "1.2590313314e-4", "-4.4401824712e-6"],
        "g": ["0", "-0.0505883808", "0.0161566272", "-0.05", "0.03"],
        "f": ["0.0028020719", "0", "0", "0", "0"],
        "xdot": [
            "0.2",
            "0.2",
            "0.2",
            "-9.0524817628",
            "11.906914436",
            "-45.240079673",
            "0.2",
            "0.2",
            "156.15356783",
            "-304.55632777",
        ],
    },
}


@pytest.fixture(scope="module")
def wheelbot():
    return get_system("wheelbot")


@pytest.fixture(scope="module")
def terms(wheelbot):
    x, u, th = ca.SX.sym("x", 10), ca.SX.sym("u", 2), ca.SX.sym("t", 11)
    return ca.Function("terms", [x, u, th], [*model_terms(x, u, th), wheelbot.dynamics(x, u, th)])


def _evaluate(terms, theta, x=X_TEST, u=U_TEST) -> dict[str, np.ndarray]:
    m, b, g, f, xdot = (np.asarray(v) for v in terms(x, u, theta))
    return {"M": m, "b": b.ravel(), "g": g.ravel(), "f": f.ravel(), "xdot": xdot.ravel()}


def _check_printed(name: str, computed: np.ndarray, printed) -> None:
    """|computed − printed| ≤ half a unit of the printed value's last digit; values printed with
    fewer than 6 significant digits are exact (0, 0.2 = ψ̇, 3.8513e-3 = A_y + κ): 1e-15 relative."""
    printed = np.asarray(printed, dtype=object)
    for idx in np.ndindex(printed.shape):
        text = printed[idx]
        value = Decimal(text)
        digits = value.as_tuple()
        half_unit = float(Decimal(5) * Decimal(10) ** (digits.exponent - 1))
        tol = 1e-15 * abs(float(value)) + (half_unit if len(digits.digits) >= 6 else 0.0)
        assert abs(computed[idx] - float(value)) <= tol, f"{name}{list(idx)}: {computed[idx]!r} vs {text}"


@pytest.mark.parametrize("case", ["prior", "identified"])
def test_model_terms_match_the_reference_self_check(wheelbot, terms, case):
    theta = PRIOR if case == "prior" else wheelbot.theta_nominal
    got = _evaluate(terms, theta)
    for name, printed in REFERENCE[case].items():
        _check_printed(f"{case}.{name}", got[name], printed)
    # friction: f_m tanh(f_s ψ̇); the reference prints 0.005 for the prior, tanh(10) ≈ 1 − 4e-9
    np.testing.assert_allclose(got["f"][0], theta[9] * np.tanh(theta[10] * 0.2), rtol=1e-15)
    assert abs(got["f"][0] - (0.005 if case == "prior" else 0.0028020719)) < 5e-11


def test_mass_matrix_is_symmetric_positive_definite(wheelbot, terms):
    rng = np.random.default_rng(0)
    for _ in range(50):
        theta = wheelbot.random_instance(rng)
        x = rng.uniform(-1.0, 1.0, size=10) * np.array([3, 0.8, 0.8, 5, 5, 5, 10, 10, 50, 300])
        m = _evaluate(terms, theta, x, np.zeros(2))["M"]
        np.testing.assert_array_equal(m, m.T)
        assert np.linalg.eigvalsh(m)[0] > 0


def test_upright_at_rest_without_torque_is_an_equilibrium(wheelbot, terms):
    for theta in (wheelbot.theta_nominal, PRIOR):
        # yaw and both wheel angles are cyclic: any value is an equilibrium
        x = np.array([1.3, 0.0, 0.0, 0.0, 0.0, 0.0, -4.0, 7.0, 0.0, 0.0])
        np.testing.assert_array_equal(_evaluate(terms, theta, x, np.zeros(2))["xdot"], 0.0)


def test_linearisation_has_the_reference_poles(wheelbot):
    """Reference §2.7 (identified values): unstable pairs ±12.51 (pitch), ±8.84 (roll), the
    yaw-friction pole −815.7 s⁻¹ and five zero eigenvalues."""
    a, _ = wheelbot.linearisation()
    eig = np.sort_complex(np.linalg.eigvals(a))
    real = np.sort(eig.real)
    np.testing.assert_allclose(real[[0, 1, 2, -2, -1]], [-815.66, -12.505, -8.838, 8.838, 12.505], atol=5e-3)
    assert np.sum(np.abs(eig) < 1e-9) == 5


def test_parameter_metadata(wheelbot):
    assert wheelbot.parameter_names == (
        "m_WR",
        "m_B",
        "I_Wxz_Ryz",
        "I_Wy_Rx",
        "I_Bx",
        "I_By",
        "I_Bz",
        "r_W",
        "l_WB",
        "fric_magn",
        "fric_slope",
    )
    assert [p.unit for p in wheelbot.parameters] == ["kg", "kg"] + ["kg m^2"] * 5 + ["m", "m", "N m", "s/rad"]
    np.testing.assert_allclose(
        wheelbot.theta_bound, [0.05, 0.1, 20e-6, 50e-6, 1e-4, 1e-4, 1e-4, 0.005, 0.005, 0.01, 50.0]
    )
    assert wheelbot.theta_nominal[3] == 0.00010279151990686121 and wheelbot.theta_nominal[10] == 119.99742098981706
    assert all(p.physical_min > 0 for p in wheelbot.parameters)
    assert (wheelbot.nx, wheelbot.nu, wheelbot.n_theta) == (10, 2, 11)
    rng = np.random.default_rng(1)
    draws = np.array([wheelbot.random_instance(rng) for _ in range(500)])
    lo = np.array([p.physical_min for p in wheelbot.parameters])
    assert np.all(draws >= lo) and np.all(np.abs(draws - wheelbot.theta_nominal) <= wheelbot.theta_bound + 1e-15)
    assert np.any(draws[:, 9] == lo[9])  # fric_magn's range reaches below 0: clipped to its physical minimum


def test_declared_symmetries_hold_on_the_dynamics_for_any_parameters(wheelbot):
    x_sym, u_sym, t_sym = ca.SX.sym("x", 10), ca.SX.sym("u", 2), ca.SX.sym("t", 11)
    f = ca.Function("f", [x_sym, u_sym, t_sym], [wheelbot.dynamics(x_sym, u_sym, t_sym)])
    rng = np.random.default_rng(4)
    assert len(wheelbot.symmetries) == 3
    for theta in (wheelbot.theta_nominal, PRIOR, wheelbot.random_instance(rng)):
        for _ in range(3):
            x = rng.uniform(-1.0, 1.0, size=10) * np.array([3, 0.5, 0.5, 5, 5, 5, 10, 10, 50, 300])
            u = rng.uniform(-0.35, 0.35, size=2)
            fx = np.asarray(f(x, u, theta)).ravel()
            for sx, su in wheelbot.symmetries:
                sx, su = np.asarray(sx), np.asarray(su)
                np.testing.assert_allclose(np.asarray(f(sx * x, su * u, theta)).ravel(), sx * fx, rtol=1e-12, atol=1e-9)
    # a sign pattern that is not a symmetry fails the same check: the test can tell
    flip_roll = np.ones(10)
    flip_roll[[1, 4]] = -1
    x = np.array([0.2, 0.1, 0.1, 1.0, 0.5, 0.3, 0.0, 0.0, 2.0, 40.0])
    u = np.array([0.1, -0.05])
    fx = np.asarray(f(x, u, wheelbot.theta_nominal)).ravel()
    assert np.max(np.abs(np.asarray(f(flip_roll * x, u, wheelbot.theta_nominal)).ravel() - flip_roll * fx)) > 1e-3
    # the balancing LQR (the OCP's terminal cost) respects them too: K S_b = S_u K
    _, k = wheelbot.lqr
    for sx, su in wheelbot.symmetries:
        sb = np.asarray(sx, dtype=float)[wheelbot.balance_states]
        np.testing.assert_allclose(k * sb[None, :], np.asarray(su, dtype=float)[:, None] * k, atol=1e-9)
