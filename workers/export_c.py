"""Embedded C99 export of π(s, θ): both networks, the normalisation, the adaptation step and the
card's structure around them (the plain AMPC's clip, or the fixed feedback, the residual's clip
and the angle cut-off of ``lqr_residual``) in one header/source pair that depends on nothing but
<math.h> (as the paper ran its networks on a microcontroller). Doubles throughout; change
``REAL`` to float for an FPU without doubles."""

from __future__ import annotations

import numpy as np

from workers.model_card import ModelCard, Network, layer_activations
from workers.structures import LqrResidualStructure


def _array(name: str, values: np.ndarray) -> str:
    flat = np.asarray(values, dtype=float).ravel()
    body = ",\n    ".join(", ".join(f"{v:.17g}" for v in flat[i : i + 6]) for i in range(0, flat.size, 6))
    return f"static const REAL {name}[{flat.size}] = {{\n    {body}\n}};\n"


_ACT = {
    "tanh": "tanh(z)",
    "relu": "(z > 0 ? z : 0)",
    "gelu": "0.5 * z * (1.0 + tanh(0.7978845608028654 * (z + 0.044715 * z * z * z)))",
}


def _network(prefix: str, name: str, net: Network) -> tuple[str, str, int]:
    """Weight arrays and an evaluation function ``<prefix>_<name>(const REAL *in, REAL *out)``."""
    arrays = []
    widths = [net.n_in] + [w.shape[0] for w in net.weights]
    lines = [
        f"static void {prefix}_{name}(const REAL *in, REAL *out)",
        "{",
        f"    REAL a[{max(widths)}], b[{max(widths)}];",
        "    int i, j;",
        f"    for (i = 0; i < {widths[0]}; ++i) a[i] = in[i];",
    ]
    n_layers = len(net.weights)
    acts = layer_activations(net.activation, n_layers - 1)
    for k, (w, bias) in enumerate(zip(net.weights, net.biases, strict=True)):
        # weights stored transposed (in × out): the inner loop runs over contiguous outputs,
        # which compilers vectorise without reordering a floating-point sum
        arrays.append(_array(f"{prefix}_{name}_w{k}", w.T))
        arrays.append(_array(f"{prefix}_{name}_b{k}", bias))
        n_out, n_in = w.shape
        last = k == n_layers - 1
        act = "z" if last else _ACT[acts[k]]
        target = "out" if last else "b"
        lines += [
            f"    for (i = 0; i < {n_out}; ++i) b[i] = {prefix}_{name}_b{k}[i];",
            f"    for (j = 0; j < {n_in}; ++j) {{",
            "        const REAL aj = a[j];",
            f"        for (i = 0; i < {n_out}; ++i) b[i] += {prefix}_{name}_w{k}[j * {n_out} + i] * aj;",
            "    }",
            f"    for (i = 0; i < {n_out}; ++i) {{",
            "        const REAL z = b[i];",
            f"        {target}[i] = {act};",
            "    }",
        ]
        if not last:
            lines.append(f"    for (i = 0; i < {n_out}; ++i) a[i] = b[i];")
    if net.skip is not None:
        n_out, n_in = net.skip.shape
        arrays.append(_array(f"{prefix}_{name}_skip", net.skip.T))
        lines += [
            f"    for (j = 0; j < {n_in}; ++j) {{",
            "        const REAL xj = in[j];",
            f"        for (i = 0; i < {n_out}; ++i) out[i] += {prefix}_{name}_skip[j * {n_out} + i] * xj;",
            "    }",
        ]
    lines.append("}")
    return "".join(arrays), "\n".join(lines) + "\n", widths[0]


def _structure(card: ModelCard, prefix: str) -> tuple[str, str, str, str]:
    """(the law for the header's comment, its constant arrays, the per-input lines after the
    adaptation step, the lines after the loop over the inputs) of the card's structure."""
    structure = card.structure
    nx = len(card.state_names)
    clip = [
        f"        if (u[i] < {prefix}_u_min[i]) u[i] = {prefix}_u_min[i];",
        f"        if (u[i] > {prefix}_u_max[i]) u[i] = {prefix}_u_max[i];",
    ]
    if not isinstance(structure, LqrResidualStructure):
        return " * u = clip(U(s) + G(s) (theta - theta_nom), u_min, u_max)", "", "\n".join(clip), ""
    law = (
        " * u = clip(-K s + clip(U(s) + G(s) (theta - theta_nom), -r_max, r_max), u_min, u_max),\n"
        f" * u = 0 where |s_j| > {structure.cutoff_angle:.17g} for j in {list(structure.cutoff_states)}"
    )
    arrays = _array(f"{prefix}_gain", structure.gain_matrix(nx)) + _array(
        f"{prefix}_residual_limit", structure.residual_limit
    )
    per_input = [
        f"        if (u[i] < -{prefix}_residual_limit[i]) u[i] = -{prefix}_residual_limit[i];",
        f"        if (u[i] > {prefix}_residual_limit[i]) u[i] = {prefix}_residual_limit[i];",
        f"        for (j = 0; j < {nx}; ++j) u[i] -= {prefix}_gain[i * {nx} + j] * state[j];",
        *clip,
    ]
    tilted = " || ".join(f"fabs(state[{j}]) > {structure.cutoff_angle:.17g}" for j in structure.cutoff_states)
    after = f"    if ({tilted}) {{\n        for (i = 0; i < {card.nu}; ++i) u[i] = 0;\n    }}\n" if tilted else ""
    return law, arrays, "\n".join(per_input), after


def export_c(card: ModelCard, prefix: str = "paampc") -> tuple[str, str]:
    """(header, source) of the policy of ``card`` (see workers.policy)."""
    nx, nu, nt = len(card.state_names), card.nu, card.n_theta
    up = prefix.upper()
    norm = card.normalisation
    angles = set(card.angle_states)
    n_feat = nx + len(angles)
    law, structure_arrays, per_input, after = _structure(card, prefix)
    header = f"""/* Generated by paampc: parameter-adaptive AMPC for {card.system}. Do not edit.
{law}
 * state: {", ".join(card.state_names)}; theta: {", ".join(card.parameter_names)}
 */
#ifndef {up}_POLICY_H
#define {up}_POLICY_H
#ifndef REAL
#define REAL double
#endif
#define {up}_NX {nx}
#define {up}_NU {nu}
#define {up}_NTHETA {nt}
extern const REAL {prefix}_theta_nominal[{nt}];
/* U(s): nominal inputs */
void {prefix}_nominal_action(const REAL state[{nx}], REAL u[{nu}]);
/* G(s): sensitivities du/dtheta, row-major (nu x ntheta) */
void {prefix}_sensitivity(const REAL state[{nx}], REAL g[{nu * nt}]);
/* pi(s, theta) */
void {prefix}_policy(const REAL state[{nx}], const REAL theta[{nt}], REAL u[{nu}]);
#endif
"""
    feats = []
    k = 0
    for i in range(nx):
        if i in angles:
            feats.append(f"    z[{k}] = (sin(state[{i}]) - {prefix}_in_mean[{k}]) / {prefix}_in_scale[{k}];")
            feats.append(
                f"    z[{k + 1}] = (cos(state[{i}]) - {prefix}_in_mean[{k + 1}]) / {prefix}_in_scale[{k + 1}];"
            )
            k += 2
        else:
            feats.append(f"    z[{k}] = (state[{i}] - {prefix}_in_mean[{k}]) / {prefix}_in_scale[{k}];")
            k += 1
    arr_u, fn_u, _ = _network(prefix, "action_net", card.action_net)
    arr_g, fn_g, _ = _network(prefix, "sensitivity_net", card.sensitivity_net)
    source = f"""/* Generated by paampc. Do not edit. */
#include <math.h>
#include "{prefix}_policy.h"

const REAL {prefix}_theta_nominal[{nt}] = {{{", ".join(f"{v:.17g}" for v in card.theta_nominal)}}};
{_array(f"{prefix}_in_mean", norm.input_mean)}{_array(f"{prefix}_in_scale", norm.input_scale)}\
{_array(f"{prefix}_u_mean", norm.u_mean)}{_array(f"{prefix}_u_scale", norm.u_scale)}\
{_array(f"{prefix}_g_mean", norm.g_mean)}{_array(f"{prefix}_g_scale", norm.g_scale)}\
{_array(f"{prefix}_u_min", card.u_min)}{_array(f"{prefix}_u_max", card.u_max)}{structure_arrays}
{arr_u}
{arr_g}
{fn_u}
{fn_g}
static void {prefix}_features(const REAL state[{nx}], REAL z[{n_feat}])
{{
{chr(10).join(feats)}
}}

void {prefix}_nominal_action(const REAL state[{nx}], REAL u[{nu}])
{{
    REAL z[{n_feat}], y[{nu}];
    int i;
    {prefix}_features(state, z);
    {prefix}_action_net(z, y);
    for (i = 0; i < {nu}; ++i) u[i] = y[i] * {prefix}_u_scale[i] + {prefix}_u_mean[i];
}}

void {prefix}_sensitivity(const REAL state[{nx}], REAL g[{nu * nt}])
{{
    REAL z[{n_feat}], y[{nu * nt}];
    int i;
    {prefix}_features(state, z);
    {prefix}_sensitivity_net(z, y);
    for (i = 0; i < {nu * nt}; ++i) g[i] = y[i] * {prefix}_g_scale[i] + {prefix}_g_mean[i];
}}

void {prefix}_policy(const REAL state[{nx}], const REAL theta[{nt}], REAL u[{nu}])
{{
    REAL g[{nu * nt}];
    int i, j;
    {prefix}_nominal_action(state, u);
    {prefix}_sensitivity(state, g);
    for (i = 0; i < {nu}; ++i) {{
        for (j = 0; j < {nt}; ++j) u[i] += g[i * {nt} + j] * (theta[j] - {prefix}_theta_nominal[j]);
{per_input}
    }}
{after}}}
"""
    return header, source
