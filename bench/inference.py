"""Single-state latency of π(s, θ) for a cartpole model in PyTorch, numpy, ONNX Runtime (when
installed) and compiled C, measured in one run (median and p99, µs).

    .venv/bin/python bench/inference.py [--model DIR]   (default: the shipped model, else a fresh
                                                          untrained one with the default sizes)
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from services.model_store import export_onnx
from services.training import NetworkSettings, TrainingSettings, card_network, system_card, torch_policy
from workers.export_c import export_c
from workers.model_card import CARD_FILE, ModelCard, Normalisation, load_model_card
from workers.policy import AmpcPolicy
from workers.systems import get_system

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "models" / "cartpole"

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
    double s[4] = {0.05, 3.0, 0.1, -0.5}, th[5], u[1], sink = 0;
    int i, j;
    for (j = 0; j < 5; ++j) th[j] = paampc_theta_nominal[j] * 1.01;
    for (i = 0; i < N; ++i) {
        struct timespec a, b;
        s[1] = 3.0 + 1e-4 * (i % 100);
        clock_gettime(CLOCK_MONOTONIC, &a);
        paampc_policy(s, th, u);
        clock_gettime(CLOCK_MONOTONIC, &b);
        sink += u[0];
        t[i] = (b.tv_sec - a.tv_sec) * 1e6 + (b.tv_nsec - a.tv_nsec) * 1e-3;
    }
    qsort(t, N, sizeof t[0], cmp);
    printf("%f %f %f\n", t[N / 2], t[(int)(N * 0.99)], sink);
    return 0;
}
"""


def _stats(times: list[float]) -> tuple[float, float]:
    arr = np.array(times) * 1e6
    return float(np.median(arr)), float(np.percentile(arr, 99))


def _time(fn, n: int = 3000) -> tuple[float, float]:
    for _ in range(100):
        fn()
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return _stats(out)


def untrained_card() -> ModelCard:
    """A cartpole model of the default sizes with random weights: latency does not depend on the
    values."""
    import torch

    from services.training import _mlp

    st = TrainingSettings()
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    return system_card(
        get_system("cartpole"),
        0.1,
        Normalisation(rng.normal(size=5), np.ones(5), [0.0], [9.0], np.zeros(5), np.ones(5)),
        card_network(_mlp(5, 1, NetworkSettings(st.action.hidden)), "tanh"),
        card_network(_mlp(5, 5, NetworkSettings(st.sensitivity.hidden)), "tanh"),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=SHIPPED)
    args = ap.parse_args()
    if (args.model / CARD_FILE).exists():
        card, which = load_model_card(args.model, "cartpole"), str(args.model)
    else:
        card, which = untrained_card(), "untrained model of the default sizes"
    hidden_u = list(card.action_net.hidden)
    hidden_g = list(card.sensitivity_net.hidden)
    state = np.array([0.05, 3.0, 0.1, -0.5])
    theta = card.theta_nominal * 1.01
    rows = []

    import torch

    torch.set_num_threads(1)
    tp = torch_policy(card)
    ts, tt = torch.from_numpy(state[None]), torch.from_numpy(theta[None])

    def run_torch():
        with torch.inference_mode():
            tp(ts, tt)

    rows.append(("PyTorch (eager, 1 thread)", *_time(run_torch)))
    pol = AmpcPolicy(card)
    rows.append(("numpy (api.client)", *_time(lambda: pol(state, theta))))
    try:
        import onnxruntime as ort

        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "m.onnx"
            export_onnx(card, path)
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = 1
            sess = ort.InferenceSession(str(path), opts)
            feed = {"state": state[None], "theta": theta[None]}
            rows.append(("ONNX Runtime (1 thread)", *_time(lambda: sess.run(None, feed))))
    except ImportError:
        rows.append(("ONNX Runtime", float("nan"), float("nan")))
    with tempfile.TemporaryDirectory() as tmp:
        header, source = export_c(card)
        (Path(tmp) / "paampc_policy.h").write_text(header)
        (Path(tmp) / "paampc_policy.c").write_text(source)
        (Path(tmp) / "bench.c").write_text(C_HARNESS)
        exe = Path(tmp) / "bench"
        subprocess.run(
            [
                "gcc",
                "-std=c99",
                "-O2",
                "-o",
                str(exe),
                str(Path(tmp) / "bench.c"),
                str(Path(tmp) / "paampc_policy.c"),
                "-lm",
            ],
            check=True,
        )
        med, p99, _ = (
            float(v) for v in subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.split()
        )
        rows.append(("C99 (gcc -O2)", med, p99))
    print(f"== π(s, θ) single-state latency: {which}; Ũ {hidden_u}, G̃ {hidden_g} ==")
    for name, med, p99 in rows:
        print(f"{name:<28} median {med:8.2f} µs   p99 {p99:8.2f} µs")
    c_med = rows[-1][1]
    np_med = rows[1][1]
    print(f"targets: C < 20 µs (ratio {c_med / 20:.2f}), numpy < 100 µs (ratio {np_med / 100:.2f})")


if __name__ == "__main__":
    main()
