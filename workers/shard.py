"""The shard task's numerics: deterministic samples of one shard → one Arrow table.

A shard is a contiguous range of global sample indices of a job. Every sample's initial
state, multi-start seed and whether it is finite-difference checked derive from
(job seed, global sample index) alone, so a retried shard reproduces the same rows.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from functools import lru_cache

import numpy as np
import pyarrow as pa

import workers
from workers.errors import InvalidInputError
from workers.job import ShardSpec, closed_loop_noise
from workers.model_card import load_model_card
from workers.ocp import ParametricOcp
from workers.plant import Plant
from workers.policy import AmpcPolicy
from workers.sample import SampleResult, SampleStatus, sample_rng, solve_sample_continued, worse_optimum
from workers.systems import get_system
from workers.task_sampling import task_samples

SCHEMA_VERSION = 4
"""Version of the sample-row layout below; stored in the schema metadata. 2 added the flat
first-step columns (u0, du0_dtheta, du0_dx0) and ``fd_x0_max_rel_error``; readers derive u0 and
du0_dtheta of version-1 datasets from the first step of u_opt and du_dtheta. 3 added
``continued`` and ``multistart_cost`` (task sampling's continued solves and their check). 4 added
``solver``, the NLP solver that found each row's solution (IPOPT in every older dataset)."""


@dataclass
class ShardResult:
    """Summary of a finished shard, returned by the task and recorded in the manifest."""

    shard_index: int
    n_rows: int
    status_counts: dict[str, int]
    fd_checked: int
    fd_passed: int
    compute_time_s: float
    solve_time_s: float
    starts_used: int
    path: str = ""
    size_bytes: int = 0
    node_id: str = ""
    extra: dict[str, object] = field(default_factory=dict)

    @property
    def accepted(self) -> int:
        return self.status_counts.get(SampleStatus.OK.value, 0)

    def to_json(self) -> dict[str, object]:
        return asdict(self)


@lru_cache(maxsize=8)
def cached_ocp(system_name: str, solver_options: tuple[tuple[str, float], ...] = ()) -> ParametricOcp:
    """One OCP (and its compiled solvers) per worker process, system and solver options."""
    system = get_system(system_name)
    return ParametricOcp(system, system.ocp_settings.model_copy(update=dict(solver_options)))


def arrow_schema(ocp: ParametricOcp, spec: ShardSpec) -> pa.Schema:
    """The schema of sample rows, with provenance in its metadata (JSON values)."""
    sys = ocp.system
    n, nu, nx, nt = ocp.settings.horizon, sys.nu, sys.nx, sys.n_theta
    f64 = pa.float64()

    def flat(name: str, shape: list[int]) -> pa.Field:
        # the first step per row as a plain fixed_size_list<double> (no extension type), so pandas,
        # DuckDB and polars read it as it is; the field's metadata holds its row-major shape
        return pa.field(name, pa.list_(f64, int(np.prod(shape))), metadata={"shape": json.dumps(shape)})

    fields = [
        pa.field("job_id", pa.string(), nullable=False),
        pa.field("shard_index", pa.int32(), nullable=False),
        pa.field("sample_index", pa.int64(), nullable=False),
        pa.field("seed", pa.int64(), nullable=False),
        pa.field("x0", pa.fixed_shape_tensor(f64, [nx]), nullable=False),
        pa.field("u_opt", pa.fixed_shape_tensor(f64, [n, nu])),
        pa.field("x_opt", pa.fixed_shape_tensor(f64, [n + 1, nx])),
        pa.field("du_dtheta", pa.fixed_shape_tensor(f64, [n, nu, nt])),
        flat("u0", [nu]),
        flat("du0_dtheta", [nu, nt]),
        flat("du0_dx0", [nu, nx]),
        pa.field("cost", f64),
        pa.field("status", pa.string(), nullable=False),
        pa.field("ipopt_status", pa.string(), nullable=False),
        pa.field("solver", pa.string(), nullable=False),
        pa.field("iterations", pa.int32(), nullable=False),
        pa.field("starts_used", pa.int32(), nullable=False),
        pa.field("solve_time_s", f64, nullable=False),
        pa.field("sensitivity_time_s", f64, nullable=False),
        pa.field("kkt_residual", f64),
        pa.field("licq", pa.bool_()),
        pa.field("strict_complementarity", pa.bool_()),
        pa.field("second_order", pa.bool_()),
        pa.field("n_active", pa.int32()),
        pa.field("n_weakly_active", pa.int32()),
        pa.field("fd_checked", pa.bool_(), nullable=False),
        pa.field("fd_max_rel_error", f64),
        pa.field("fd_x0_max_rel_error", f64),
        pa.field("error", pa.string()),
        pa.field("continued", pa.bool_(), nullable=False),
        pa.field("multistart_cost", f64),
    ]
    job = spec.job
    region = job.sampling_region(sys)
    meta = {
        **sys.metadata(),
        "dt": ocp.settings.dt,
        "horizon": n,
        "solver_options": ocp.settings.as_dict(),
        "solver": ocp.settings.solver,
        "region": {"lower": list(region.lower), "upper": list(region.upper)},
        "sampling": {
            "mode": job.sampling,
            "rollout_steps": job.rollout_steps,
            "input_noise": closed_loop_noise(sys),
            "policy_model": job.policy_model,
        },
        "job_id": spec.job_id,
        "seed": job.seed,
        "code_version": workers.__version__,
        "schema_version": SCHEMA_VERSION,
    }
    return pa.schema(fields, metadata={"paampc": json.dumps(meta)})


def _flat_column(values: list[np.ndarray | None], size: int) -> pa.FixedSizeListArray:
    """Rows of ``size`` doubles (each value raveled row-major); None is a null row."""
    flat = np.zeros((len(values), size))
    mask = np.zeros(len(values), dtype=bool)
    for i, v in enumerate(values):
        if v is None:
            mask[i] = True
        else:
            flat[i] = np.asarray(v, dtype=float).ravel()
    return pa.FixedSizeListArray.from_arrays(pa.array(flat.ravel(), pa.float64()), size, mask=pa.array(mask))


def _tensor_column(values: list[np.ndarray | None], typ: pa.FixedShapeTensorType) -> pa.ExtensionArray:
    return pa.ExtensionArray.from_storage(typ, _flat_column(values, int(np.prod(typ.shape))))


def rows_to_table(schema: pa.Schema, spec: ShardSpec, results: list[SampleResult]) -> pa.Table:
    """Arrow table of a shard's sample results in sample order."""
    idx = [spec.first_sample + i for i in range(len(results))]
    cols: dict[str, pa.Array] = {
        "job_id": pa.array([spec.job_id] * len(results), pa.string()),
        "shard_index": pa.array([spec.shard_index] * len(results), pa.int32()),
        "sample_index": pa.array(idx, pa.int64()),
        "seed": pa.array([spec.job.seed] * len(results), pa.int64()),
    }
    for name in ("x0", "u_opt", "x_opt", "du_dtheta"):
        cols[name] = _tensor_column([getattr(r, name) for r in results], schema.field(name).type)
    first_steps = {
        "u0": [None if r.u_opt is None else r.u_opt[0] for r in results],
        "du0_dtheta": [None if r.du_dtheta is None else r.du_dtheta[0] for r in results],
        "du0_dx0": [r.du0_dx0 for r in results],
    }
    for name, values in first_steps.items():
        cols[name] = _flat_column(values, schema.field(name).type.list_size)
    scalar = [f.name for f in schema if f.name not in cols]
    for name in scalar:
        values = [getattr(r, name) for r in results]
        if name == "status":
            values = [v.value for v in values]
        cols[name] = pa.array(values, schema.field(name).type)
    return pa.Table.from_arrays([cols[f.name] for f in schema], schema=schema)


def _driving_policy(spec: ShardSpec) -> Callable[[np.ndarray], np.ndarray] | None:
    """π(·, θ_nom) of ``spec.policy_model`` for policy sampling; None for the other modes."""
    job = spec.job
    if job.sampling != "policy":
        return None
    if not job.policy_model:
        raise InvalidInputError("policy_model", "policy sampling needs the model that drives the runs")
    policy = AmpcPolicy(load_model_card(job.policy_model, job.system, field="policy_model"))
    return lambda x: policy(x, None)


def run_shard(spec: ShardSpec, should_stop: Callable[[], bool] | None = None) -> tuple[pa.Table, ShardResult]:
    """Solve every sample of a shard; returns its table and summary.

    ``should_stop`` is polled between samples; when it returns True the shard stops early and
    the partial table is returned (the caller decides whether to commit it).
    """
    job = spec.job
    job.validate()
    ocp = cached_ocp(job.system, job.solver_options)
    t0 = time.perf_counter()
    if job.sampling == "task":
        results = task_samples(spec, ocp, should_stop)
    else:
        results = _region_samples(spec, ocp, should_stop)
    table = rows_to_table(arrow_schema(ocp, spec), spec, results)
    counts: dict[str, int] = {s.value: 0 for s in SampleStatus}
    for r in results:
        counts[r.status.value] += 1
    summary = ShardResult(
        shard_index=spec.shard_index,
        n_rows=len(results),
        status_counts=counts,
        fd_checked=sum(r.fd_checked for r in results),
        fd_passed=sum(r.fd_agrees for r in results),
        compute_time_s=time.perf_counter() - t0,
        solve_time_s=sum(r.solve_time_s for r in results),
        starts_used=sum(r.starts_used for r in results),
        extra=continuation_summary(results),
    )
    return table, summary


def continuation_summary(results: list[SampleResult]) -> dict[str, object]:
    """How the continued solves fared: how many samples were continued, how many of those the
    full multi-start re-solved, and how many of those it found a lower cost for
    (:func:`workers.sample.worse_optimum`): the continuation's worse optima. Empty without any."""
    continued = [r for r in results if r.continued]
    if not continued:
        return {}
    checked = [r for r in continued if r.multistart_cost is not None and r.cost is not None]
    worse = sum(worse_optimum(r.cost, r.multistart_cost) for r in checked)  # type: ignore[arg-type]
    return {"continued": len(continued), "multistart_checked": len(checked), "worse_optimum": int(worse)}


def _region_samples(spec: ShardSpec, ocp: ParametricOcp, should_stop: Callable[[], bool] | None) -> list[SampleResult]:
    """Samples of the region modes (uniform, closed_loop, policy), by multi-start; with the job's
    ``warm_start`` each later state of a run is solved from the solution before it
    (:func:`workers.sample.solve_sample_continued`)."""
    job = spec.job
    sys = ocp.system
    region = job.sampling_region(sys)
    noise = closed_loop_noise(sys)
    results: list[SampleResult] = []
    plant = Plant(sys, control_dt=ocp.settings.dt) if job.sampling != "uniform" else None
    driver = _driving_policy(spec)
    lo, hi = np.asarray(sys.u_min), np.asarray(sys.u_max)
    previous = None
    for i in range(spec.n_samples):
        if should_stop is not None and should_stop():
            break
        k = spec.first_sample + i
        rng = sample_rng(job.seed, k)
        x0 = region.sample(rng)
        prev = results[-1] if results else None
        from_previous = None
        if plant is not None and i % job.rollout_steps and prev is not None and (driver or prev.u_opt is not None):
            # continue the run: the plant under the MPC's (or the driving policy's) input plus noise
            u_run = driver(prev.x0) if driver else prev.u_opt[0]
            u = np.clip(u_run + rng.normal(0.0, noise, size=sys.nu), lo, hi)
            x_next = plant.step(prev.x0, u)
            wrapped = x_next.copy()
            for a in sys.angle_states:  # the OCP is 2π-periodic in its angles: keep them in [-π, π)
                wrapped[a] = (x_next[a] + np.pi) % (2 * np.pi) - np.pi
            if np.all(np.isfinite(wrapped)) and region.contains(wrapped, margin=1.0):
                x0 = wrapped
                # a wrapped angle moves the state by 2π: the shifted solution no longer starts near it
                from_previous = previous if job.warm_start and np.allclose(wrapped, x_next) else None
        solver_seed = int(rng.integers(0, 2**31 - 1))
        check = bool(rng.random() < job.check_fraction)
        sample, previous = solve_sample_continued(ocp, x0, solver_seed, from_previous, check_fd=check)
        results.append(sample)
    return results
