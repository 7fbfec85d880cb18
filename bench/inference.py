"""Single-state latency of π(s, θ) for a model of any registered system in numpy (AmpcPolicy),
PyTorch, ONNX Runtime (when installed) and compiled C, measured in one run (median and p99, µs),
after checking that all of them agree (structure included) on random states and θ.

    .venv/bin/python bench/inference.py [--system NAME] [--model DIR]

--model: a trained model (its card names the system; --system, if given, must match). Without
it: the shipped models/cartpole for the cartpole, else an untrained model with the system's own
default networks, policy structure and period, random weights (latency does not depend on them).
Exits 1 if numpy, ONNX or C differs from torch by more than 1e-6 in any input.
"""

from __future__ import annotations

import argparse
import itertools
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from services.model_store import export_onnx
from workers.export_c import export_c
from workers.model_card import CARD_FILE, ModelCard, ModelError, Network, Normalisation, load_model_card
from workers.policy import AmpcPolicy, state_features
from workers.systems import get_system, system_names
from workers.systems.base import System
from workers.systems.defaults import NetworkSettings
from workers.training.networks import torch_policy
from workers.training.structure import policy_structure, system_card

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "models" / "cartpole"
TOLERANCE = 1e-6
"""Largest |Δu| (input units) allowed between any evaluator and torch."""
TARGETS_US = {"C99 (gcc -O2)": 50.0, "numpy (AmpcPolicy)": 300.0}
"""Median µs per evaluation: the paper ran the wheelbot's policy in < 300 µs on a Raspberry Pi CM4
at 200 Hz; the same targets serve for every system."""

# stdin: a count, then that many rows of state and θ; stdout: u of every row, then the median,
# p99 and a sink of timing row 0 (perturbed per call so that nothing can be hoisted out of the loop)
C_HARNESS = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "paampc_policy.h"
static int cmp(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}
int main(void) {
    enum { N = 20000 };
    static double t[N];
    double s[PAAMPC_NX], th[PAAMPC_NTHETA], u[PAAMPC_NU], s0[PAAMPC_NX], th0[PAAMPC_NTHETA], sink = 0;
    int i, j, k, rows;
    if (scanf("%d", &rows) != 1 || rows < 1) return 2;
    for (k = 0; k < rows; ++k) {
        for (j = 0; j < PAAMPC_NX; ++j) if (scanf("%lf", &s[j]) != 1) return 2;
        for (j = 0; j < PAAMPC_NTHETA; ++j) if (scanf("%lf", &th[j]) != 1) return 2;
        if (k == 0) for (j = 0; j < PAAMPC_NX; ++j) s0[j] = s[j];
        if (k == 0) for (j = 0; j < PAAMPC_NTHETA; ++j) th0[j] = th[j];
        paampc_policy(s, th, u);
        for (j = 0; j < PAAMPC_NU; ++j) printf("%.17g ", u[j]);
        printf("\n");
    }
    for (i = 0; i < N; ++i) {
        struct timespec a, b;
        s0[0] += (i % 2 ? -1e-6 : 1e-6);
        clock_gettime(CLOCK_MONOTONIC, &a);
        paampc_policy(s0, th0, u);
        clock_gettime(CLOCK_MONOTONIC, &b);
        sink += u[0];
        t[i] = (b.tv_sec - a.tv_sec) * 1e6 + (b.tv_nsec - a.tv_nsec) * 1e-3;
    }
    qsort(t, N, sizeof t[0], cmp);
    printf("%f %f %f\n", t[N / 2], t[(int)(N * 0.99)], sink);
    return 0;
}
"""


def _time(fn: Callable[[], object], n: int = 3000) -> tuple[float, float]:
    """(median, p99) µs of single calls of ``fn`` after a warm-up."""
    for _ in range(100):
        fn()
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t0
    return float(np.median(out) * 1e6), float(np.percentile(out, 99) * 1e6)


def _network(rng: np.random.Generator, n_in: int, n_out: int, net: NetworkSettings) -> Network:
    widths = [n_in, *net.hidden, n_out]
    weights = tuple(rng.normal(size=(o, i)) / np.sqrt(i) for i, o in itertools.pairwise(widths))
    biases = tuple(0.1 * rng.normal(size=o) for o in widths[1:])
    # a non-zero skip (a training starts it at zero) so that the agreement check covers it
    skip = 0.1 * rng.normal(size=(n_out, n_in)) if net.skip else None
    return Network(net.activation, weights, biases, skip)


def _describe(net: Network) -> str:
    """Hidden widths (``100×4`` where all equal), activation, skip."""
    h = net.hidden
    widths = f"{h[0]}×{len(h)}" if len(set(h)) == 1 else "-".join(map(str, h))
    return f"{widths} {net.activation}{' +skip' if net.skip is not None else ''}"


def untrained_card(system: System, seed: int = 0) -> ModelCard:
    """A model of ``system`` with its default networks, structure and period, random weights."""
    rng = np.random.default_rng(seed)
    structure, dt = policy_structure(system, "system", system.ocp_settings.dt)
    feats = state_features(np.array([system.default_region.sample(rng) for _ in range(256)]), system.angle_states)
    nu, nt = system.nu, system.n_theta
    # outputs scaled to the input bounds (and G̃ Δθ to them across the tuning box) so that the
    # check states reach the clips
    u_scale = np.maximum(np.abs(system.u_min), np.abs(system.u_max))
    g_scale = np.outer(u_scale, 1.0 / system.theta_bound).ravel()
    norm = Normalisation(feats.mean(0), feats.std(0), np.zeros(nu), u_scale, np.zeros(nu * nt), g_scale)
    nets = system.networks
    n_in = feats.shape[1]
    return system_card(
        system,
        dt,
        norm,
        _network(rng, n_in, nu, nets.action),
        _network(rng, n_in, nu * nt, nets.sensitivity),
        structure=structure,
    )


def check_states(card: ModelCard, system: System, n: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """States (n, nx) and θ (n, n_theta): half in the sampling region, half in it blown up 6-fold
    (beyond a wheelbot's 0.8 rad cut-off), θ uniform in the tuning box."""
    rng = np.random.default_rng(1)
    states = np.array([system.default_region.sample(rng) for _ in range(n)])
    states[n // 2 :] *= 6.0
    lo, hi = card.theta_nominal - card.theta_bound, card.theta_nominal + card.theta_bound
    return states, rng.uniform(lo, hi, (n, card.n_theta))


def run_c(card: ModelCard, states: np.ndarray, thetas: np.ndarray) -> tuple[np.ndarray, float, float]:
    """u of every row by the exported C, and (median, p99) µs of row 0."""
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        header, source = export_c(card)
        (d / "paampc_policy.h").write_text(header)
        (d / "paampc_policy.c").write_text(source)
        (d / "bench.c").write_text(C_HARNESS)
        cmd = ["gcc", "-std=c99", "-O2", "-o", str(d / "bench"), str(d / "bench.c"), str(d / "paampc_policy.c"), "-lm"]
        subprocess.run(cmd, check=True)
        rows = "\n".join(" ".join(f"{v:.17g}" for v in row) for row in np.hstack([states, thetas]))
        out = subprocess.run(
            [str(d / "bench")], input=f"{len(states)}\n{rows}\n", capture_output=True, text=True, check=True
        ).stdout.splitlines()
    med, p99, _ = (float(v) for v in out[-1].split())
    return np.array([[float(v) for v in line.split()] for line in out[:-1]]), med, p99


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", choices=system_names(), help="default: the model's, else cartpole")
    ap.add_argument("--model", type=Path, help="a trained model directory")
    args = ap.parse_args(argv)
    name = args.system or "cartpole"
    if args.model is not None:
        try:
            card = load_model_card(args.model, args.system)
        except ModelError as exc:
            ap.error(exc.reason)
        which = f"trained {card.system} model {args.model}"
    elif name == "cartpole" and (SHIPPED / CARD_FILE).exists():
        card, which = load_model_card(SHIPPED, name), f"shipped cartpole model {SHIPPED.relative_to(ROOT)}"
    else:
        card, which = untrained_card(get_system(name)), f"untrained {name} model (random weights, seed 0)"
    system = get_system(card.system)
    sizes = (
        f"Ũ {_describe(card.action_net)}, G̃ {_describe(card.sensitivity_net)}, "
        f"{card.structure.kind} at {card.control_dt * 1e3:g} ms"
    )

    import torch

    torch.set_num_threads(1)
    tp = torch_policy(card)
    pol = AmpcPolicy(card)
    states, thetas = check_states(card, system)
    with torch.inference_mode():
        ref = tp(torch.from_numpy(states), torch.from_numpy(thetas)).numpy()
    c_u, c_med, c_p99 = run_c(card, states, thetas)
    got = {"numpy": np.array([pol(s, t) for s, t in zip(states, thetas, strict=True)]), "C": c_u}
    try:
        import onnxruntime as ort
    except ImportError:
        sess = None
    else:
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        with tempfile.TemporaryDirectory() as tmp:
            export_onnx(card, Path(tmp) / "m.onnx")
            sess = ort.InferenceSession(str(Path(tmp) / "m.onnx"), opts)
        got["ONNX"] = sess.run(None, {"state": states, "theta": thetas})[0]
    errors = {k: float(np.max(np.abs(v - ref))) for k, v in got.items()}
    print(f"== π(s, θ) single-state latency: {which}; {sizes} ==")
    print(
        f"agreement with torch on {len(states)} states/θ: "
        + ", ".join(f"{k} {e:.1e}" for k, e in errors.items())
        + f" (max |Δu|, tolerance {TOLERANCE:g})"
    )
    if any(not e <= TOLERANCE for e in errors.values()):
        print("evaluators disagree: no timing", file=sys.stderr)
        sys.exit(1)

    state, theta = states[0], thetas[0]
    ts, tt = torch.from_numpy(state[None]), torch.from_numpy(theta[None])

    def run_torch() -> None:
        with torch.inference_mode():
            tp(ts, tt)

    rows = {"numpy (AmpcPolicy)": _time(lambda: pol(state, theta)), "PyTorch (eager, 1 thread)": _time(run_torch)}
    if sess is not None:
        feed = {"state": state[None], "theta": theta[None]}
        rows["ONNX Runtime (1 thread)"] = _time(lambda: sess.run(None, feed))
    else:
        rows["ONNX Runtime (not installed)"] = (float("nan"), float("nan"))
    rows["C99 (gcc -O2)"] = (c_med, c_p99)
    for label, (med, p99) in rows.items():
        print(f"{label:<28} median {med:8.2f} µs   p99 {p99:8.2f} µs")
    print(
        "targets (the paper: < 300 µs on a Raspberry Pi CM4 at 200 Hz), measured/target of the median: "
        + ", ".join(f"{k.split()[0]} < {t:g} µs: {rows[k][0] / t:.2f}" for k, t in TARGETS_US.items())
    )


if __name__ == "__main__":
    main()
