"""bench/multistart.py's homotopy variants and its reading of the starts, on known inputs."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

_spec = importlib.util.spec_from_file_location(
    "multistart", Path(__file__).resolve().parents[1] / "bench" / "multistart.py"
)
bench = importlib.util.module_from_spec(_spec)
sys.modules["multistart"] = bench  # its dataclass looks its module up
_spec.loader.exec_module(bench)  # type: ignore[union-attr]

PATH = [np.array([v]) for v in (10.0, 25.0, 50.0, 85.0, 120.0)]


def test_the_coarser_and_finer_paths_keep_both_ends():
    assert [float(x[0]) for x in bench.coarser(PATH)] == [10.0, 50.0, 120.0]
    assert [float(x[0]) for x in bench.finer(PATH)] == [10.0, 17.5, 25.0, 37.5, 50.0, 67.5, 85.0, 102.5, 120.0]


def test_the_starts_are_read_against_the_best_of_every_variant(capsys: pytest.CaptureFixture[str]) -> None:
    inf = np.inf
    # two states, three starts; state 1's best (1.0) is found only by the other variant's third start
    starts = {
        "fixed": [
            [(True, 2.0, 1.0), (True, 2.0, 1.0), (False, inf, 1.0)],
            [(False, inf, 1.0), (True, 3.0, 1.0), (True, 3.0, 1.0)],
        ],
        "finer": [
            [(True, 2.0, 2.0), (True, 3.0, 2.0), (True, 3.0, 2.0)],
            [(True, 1.5, 2.0), (True, 1.2, 2.0), (True, 1.0, 2.0)],
        ],
    }
    bench.report_starts("toy", 3, 2, 1e-6, starts)
    out = capsys.readouterr().out
    rows = {line.split(" | ")[0]: line for line in out.splitlines() if line.startswith("| ")}
    # one start: the fixed path finds state 0's best only; the finer path also state 0's, and 1.5 on state 1
    assert "| 1 | 50% / +0.00% / 1000 ms | 50% / +25.00% / 2000 ms |" in out, rows
    assert "| 3 (default) | 50% / +100.00% / 3000 ms | 100% / +0.00% / 6000 ms |" in out
    # the early stop: state 0's first two fixed starts agree (2 starts), state 1's never do (3)
    assert "production rule, fixed (≤ 3 starts, stop once 2 agree): 2.50 starts, the best of all 50%, 2500 ms" in out
