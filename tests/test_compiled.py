"""Compiled NLP functions: built once per machine into a cache of shared libraries, loaded by
every later process, the same solutions as the interpreted solver."""

from __future__ import annotations

import logging
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

from workers.compiled import CACHE_ENV, compiled_nlpsol, compiler

pytestmark = pytest.mark.skipif(compiler() is None, reason="needs a C compiler")


def _rosenbrock() -> dict[str, ca.SX]:
    x, p = ca.SX.sym("x", 2), ca.SX.sym("p", 2)
    return {"x": x, "p": p, "f": (p[0] - x[0]) ** 2 + p[1] * (x[1] - x[0] ** 2) ** 2, "g": x[0] + x[1]}


OPTIONS = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False}


def _solve(solver: ca.Function, p) -> np.ndarray:
    return np.asarray(solver(x0=[-1.0, 1.0], p=p, lbg=-10.0, ubg=1.5)["x"]).ravel()


def test_a_compiled_solver_is_built_once_and_solves_as_the_interpreted_one(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv(CACHE_ENV, str(tmp_path))
    with caplog.at_level(logging.INFO, logger="paampc.compiled"):
        compiled = compiled_nlpsol("s", "ipopt", _rosenbrock(), OPTIONS)
    assert any("compiling" in r.message for r in caplog.records)
    (library,) = tmp_path.glob("ipopt-*.so")
    interpreted = ca.nlpsol("s", "ipopt", _rosenbrock(), OPTIONS)
    for p in ([1.0, 100.0], [0.5, 10.0]):
        np.testing.assert_allclose(_solve(compiled, p), _solve(interpreted, p), atol=1e-9)
    # a warm solver of the same NLP (other options) and a later process load the same library
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="paampc.compiled"):
        compiled_nlpsol("s_warm", "ipopt", _rosenbrock(), {**OPTIONS, "ipopt.mu_init": 1e-6})
    assert not any("compiling" in r.message for r in caplog.records)
    built = library.stat().st_mtime_ns
    later = (
        "import logging, sys; logging.basicConfig(level=logging.INFO, stream=sys.stdout)\n"
        "from tests.test_compiled import _rosenbrock, _solve, OPTIONS\n"
        "from workers.compiled import compiled_nlpsol\n"
        "print(_solve(compiled_nlpsol('s', 'ipopt', _rosenbrock(), OPTIONS), [1.0, 100.0]))"
    )
    out = subprocess.run([sys.executable, "-c", later], capture_output=True, text=True, check=True).stdout
    assert "compiling" not in out and library.stat().st_mtime_ns == built
    assert sorted(p.suffix for p in tmp_path.iterdir()) == [".lock", ".so"]  # no sources or partial files left


def test_without_a_working_compiler_the_solver_runs_interpreted(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv(CACHE_ENV, str(tmp_path))
    monkeypatch.setenv("CC", "false")  # a "compiler" that fails
    with caplog.at_level(logging.WARNING, logger="paampc.compiled"):
        solver = compiled_nlpsol("s", "ipopt", _rosenbrock(), OPTIONS)
    assert any("runs interpreted" in r.message for r in caplog.records)
    interpreted = ca.nlpsol("s", "ipopt", _rosenbrock(), OPTIONS)
    np.testing.assert_allclose(_solve(solver, [1.0, 100.0]), _solve(interpreted, [1.0, 100.0]), atol=1e-12)
    assert not list(tmp_path.glob("*.so"))
    # the failure is kept: a later build does not generate and compile again
    (marker,) = tmp_path.glob("ipopt-*.failed")
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="paampc.compiled"):
        compiled_nlpsol("s", "ipopt", _rosenbrock(), OPTIONS)
    assert not any("compiling the NLP" in r.message for r in caplog.records)
    assert any("failed before" in r.message for r in caplog.records)
    marker.unlink()  # deleted, the next build tries again
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="paampc.compiled"):
        compiled_nlpsol("s", "ipopt", _rosenbrock(), OPTIONS)
    assert any("compiling the NLP" in r.message for r in caplog.records)
