"""How far the first-order expansion behind π(s, θ) holds: u*_0(s; θ) against
u*_0(s; θ_nom) + ∂u*_0/∂θ (θ − θ_nom), with θ a fraction of the way from θ_nom to a random
instance of the tuning bounds.

For states of a dataset (the states its expert visited), each with one random instance θ_r,
the OCP is solved at θ_nom (multi-start), the ∂u*/∂θ of that optimum computed, and the OCP
re-solved at θ = θ_nom + f (θ_r − θ_nom) for every fraction f, continued from the θ_nom
solution's primal-dual point (the local optimum the sensitivity describes; a re-solve that does
not converge so is left out and counted). Printed per f and per input: the mean |Δu*| of the
re-solves; the relative error ‖Δu* − (∂u*/∂θ)Δθ‖ / ‖Δu*‖ over the states of the exact expansion
(1 is what predicting no change scores) and the median of the per-state relative errors; with
``--model``, the same of the sensitivity network G̃(s)Δθ (trained on the labels of the expert's
own, continued optimum, which may be another one). The exact expansion is the best a perfect G̃
can do: where its error nears 1, telling the policy the true θ cannot help, however many
samples train G̃.

    OMP_NUM_THREADS=1 .venv/bin/python bench/first_order_range.py --dataset DIR [--model models/wheelbot]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from api.client import load_policy
from services.training_data import load_training_data
from workers.ocp import ParametricOcp
from workers.sample import label_solution
from workers.solve import resolve_warm, solve_ocp
from workers.systems import get_system


def first_input(ocp: ParametricOcp, w: np.ndarray) -> np.ndarray:
    return ocp.layout.split(w)[1][0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, required=True, action="append", help="states to expand at (repeatable)")
    ap.add_argument("--model", type=Path, help="also score this model's G̃")
    ap.add_argument("--states", type=int, default=24)
    ap.add_argument("--fractions", default="0.1,0.3,1.0")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    fractions = [float(f) for f in args.fractions.split(",")]
    data = load_training_data(args.dataset)
    system = get_system(data.metadata["system"])
    ocp, tn = ParametricOcp(system), system.theta_nominal
    policy = load_policy(args.model) if args.model else None
    rng = np.random.default_rng(args.seed)
    picked = rng.choice(len(data.states), size=min(args.states, len(data.states)), replace=False)
    rows: dict[float, list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]] = {f: [] for f in fractions}
    fallbacks = 0
    for i in picked:
        x = data.states[i]
        base = solve_ocp(ocp, x, tn)
        label = label_solution(ocp, base)  # ∂u*/∂θ of this optimum (the stored label may be another's)
        if label.du_dtheta is None:
            continue
        g_exact, u_nom = label.du_dtheta[0], first_input(ocp, base.w)
        target = system.random_instance(rng)
        g_net = None if policy is None else policy.sensitivity(x)
        for f in fractions:
            theta = tn + f * (target - tn)
            sol = resolve_warm(ocp, base, theta)
            if not sol.converged:  # a multi-start may land on another local optimum: not this branch
                fallbacks += 1
                continue
            d_theta = theta - tn
            rows[f].append(
                (first_input(ocp, sol.w) - u_nom, g_exact @ d_theta, None if g_net is None else g_net @ d_theta)
            )
    print(f"{system.name}: {len(picked)} states of {', '.join(map(str, args.dataset))}, one random instance each")
    print(f"re-solves continued from θ_nom's solution; {fallbacks} did not converge (left out)")
    names = system.input_names

    def errors(true: np.ndarray, predicted: np.ndarray) -> str:
        pooled = np.linalg.norm(true - predicted, axis=0) / np.linalg.norm(true, axis=0)
        median = np.median(np.abs(true - predicted) / np.maximum(np.abs(true), 1e-12), axis=0)
        return ", ".join(f"{n} {p:.2f} (median {m:.2f})" for n, p, m in zip(names, pooled, median, strict=True))

    for f in fractions:
        true = np.array([r[0] for r in rows[f]])
        size = ", ".join(f"{n} {m:.4f}" for n, m in zip(names, np.abs(true).mean(0), strict=True))
        exact = errors(true, np.array([r[1] for r in rows[f]]))
        line = f"{len(true)} re-solves, mean |Δu*| {size} N·m; exact expansion: {exact}"
        if policy is not None:
            line += f"; G̃: {errors(true, np.array([r[2] for r in rows[f]]))}"
        print(f"fraction {f:4.2f} of the bounds: {line}")


if __name__ == "__main__":
    main()
