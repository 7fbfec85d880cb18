"""Campaigns in the job store, and the runner that takes them through their rounds.

Each round is four steps — label (a synthesis job), train (k trainings on every dataset so far),
select (the k models on the selection instances), test (the chosen one on the test instances) —
and the step to do next is a column of the campaign's row. Every job and training a step makes
is created under an idempotency key derived from (campaign, round, step, seed), so a step that
runs again after a ``kill -9`` finds what it made before instead of making it twice; evaluations
are deterministic and are simply recomputed. Only the leader of the ``campaign`` role runs steps.
"""

from __future__ import annotations

import logging
import time
import uuid
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import ray
from ray.exceptions import RayError
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from services.background import BackgroundLoop
from services.dataset_store import Dataset
from services.idempotency import create_once, request_hash
from services.job_store import JobStore
from services.models import CampaignRow, RunState, ShardRow, TrainingRow, get_or_not_found, next_seq, utcnow
from services.training_service import TrainingStore
from workers.campaign import (
    PROBE,
    SELECTION,
    TEST,
    CampaignSpec,
    Evaluation,
    evaluate_set,
    expert_outcomes,
    instance_thetas,
    joined,
    nominal_noise_seeds,
    selection_score,
    targets_met,
)
from workers.errors import ConflictError, PaampcError
from workers.job import JobSpec
from workers.model_card import load_model_card
from workers.settings import INT32_MAX
from workers.systems import get_system
from workers.systems.defaults import DRIVEN
from workers.training import TrainingSettings

log = logging.getLogger("paampc.campaigns")

ACTIVE = ("queued", "running")
FINISHED = ("succeeded", "stopped", "failed", "cancelled")
EXPERT_OF = {TEST: "expert", SELECTION: "selection_expert"}
"""Where round 0 keeps the expert's nominal-plant episodes on the noise of each set's."""


def run_evaluation(
    model_dir: str, seed: int, which: int, n: int, round: int | None, part: int, parts: int, nominal_episodes: int = 0
) -> tuple[Evaluation, float]:
    """Body of an evaluation task (:func:`workers.campaign.evaluate_set`): the evaluation and the
    seconds it took (counted in the campaign's core-hours)."""
    t0 = time.perf_counter()
    card = load_model_card(model_dir)
    return evaluate_set(card, seed, which, n, round, part, parts, nominal_episodes), time.perf_counter() - t0


def evaluation_figures(
    parts: list[tuple[Evaluation, float]], system: str, seed: int, which: int, n: int, round: int | None
) -> dict[str, Any]:
    """The figures of an evaluation run in parts, the seconds they took together, and for a probe
    the true θ of the plants where the model did worst (:meth:`Evaluation.failures`) and when it
    crashed there told θ_nom (None: it did not)."""
    evaluation = joined([e for e, _ in parts])
    out: dict[str, Any] = evaluation.figures(seed)
    if which == PROBE:
        failed = evaluation.failures()
        thetas = instance_thetas(get_system(system), seed, which, n, round)
        out["failed_plants"] = [thetas[i].tolist() for i in failed]
        out["failed_crash_s"] = [evaluation.crash_s_nominal[i] for i in failed]
    return {**out, "seconds": sum(t for _, t in parts)}


evaluation_task = ray.remote(num_cpus=1, max_retries=1)(run_evaluation)


def run_expert(system: str, seed: int, which: int, episode: int) -> dict[str, Any]:
    """Body of one of the expert's nominal-plant episodes (on the noise of ``episode`` of the
    nominal episodes of set ``which``, :func:`workers.campaign.nominal_noise_seeds`): the reward of
    the MPC through the robot's policy structure (what the target compares with), that of the MPC
    as it is, and the seconds they took."""
    t0 = time.perf_counter()
    noise = [nominal_noise_seeds(seed, which, episode + 1)[episode]]
    ((structured, _),) = expert_outcomes(system, [None], noise, structured=True)
    ((mpc, _),) = expert_outcomes(system, [None], noise)
    return {"reward": structured, "mpc_reward": mpc, "seconds": time.perf_counter() - t0}


expert_task = ray.remote(num_cpus=1, max_retries=1)(run_expert)


class CampaignStore:
    """Campaigns in the job store's database."""

    def __init__(self, jobs: JobStore, trainings: TrainingStore) -> None:
        self.jobs, self.trainings, self.session = jobs, trainings, jobs.session

    def create(self, spec: CampaignSpec, key: str | None) -> tuple[CampaignRow, bool]:
        """Queue a campaign (the spec with the system's targets and recipe filled); returns
        (campaign, created). A repeat of an idempotency ``key`` returns the first campaign."""
        filled = spec.for_system()
        digest = request_hash(spec.model_dump(mode="json"))

        def build(s: Session) -> CampaignRow:
            row = CampaignRow(
                id=uuid.uuid4().hex[:16],
                system=spec.system,
                spec=filled.model_dump(mode="json"),
                state="queued",
                round=0,
                step="label",
                rounds=[],
                cancel_requested=False,
                idempotency_key=key,
                request_hash=digest,
                created_at=utcnow(),
                seq=next_seq(s, CampaignRow),
            )
            s.add(row)
            return row

        return create_once(self.session, CampaignRow, "campaign", key, digest, build)

    def get(self, campaign_id: str) -> CampaignRow:
        with self.session() as s:
            return get_or_not_found(s, CampaignRow, campaign_id, "campaign")

    def list(self, limit: int = 50, offset: int = 0) -> tuple[list[CampaignRow], int]:
        with self.session() as s:
            query = select(CampaignRow).order_by(CampaignRow.seq.desc()).limit(limit).offset(offset)
            return list(s.scalars(query)), int(s.scalar(select(func.count()).select_from(CampaignRow)) or 0)

    def request_cancel(self, campaign_id: str) -> CampaignRow:
        with self.session() as s:
            row = get_or_not_found(s, CampaignRow, campaign_id, "campaign", for_update=True)
            if row.state in FINISHED:
                raise ConflictError("campaign", campaign_id, row.state, "it has finished")
            row.cancel_requested = True
            s.commit()
            s.refresh(row)
            return row

    def next_active(self) -> CampaignRow | None:
        with self.session() as s:
            query = select(CampaignRow).where(CampaignRow.state.in_(ACTIVE)).order_by(CampaignRow.seq).limit(1)
            return s.scalars(query).first()

    def save(self, campaign_id: str, **values: Any) -> CampaignRow:
        """Record a step's outcome (durable before the runner acts on it)."""
        with self.session() as s:
            row = get_or_not_found(s, CampaignRow, campaign_id, "campaign", for_update=True)
            for name, value in values.items():
                setattr(row, name, value)
            s.commit()
            s.refresh(row)
            return row

    def spent_core_hours(self, row: CampaignRow) -> float:
        """Core-hours of the campaign's shards (their last attempts), trainings and evaluations."""
        job_ids = [j for r in row.rounds for j in r.get("job_ids", [])]
        training_ids = [t for r in row.rounds for t in r.get("training_ids", [])]
        seconds = sum(r.get("evaluation_seconds", 0.0) for r in row.rounds)
        with self.session() as s:
            for table, ids, key in ((ShardRow, job_ids, ShardRow.job_id), (TrainingRow, training_ids, TrainingRow.id)):
                if not ids:
                    continue
                for started, finished in s.execute(select(table.started_at, table.finished_at).where(key.in_(ids))):
                    if started is not None and finished is not None:
                        seconds += (finished - started).total_seconds()
        return seconds / 3600.0


class CampaignRunner:
    """Takes the oldest active campaign one step further at a time (on the leader only)."""

    def __init__(self, store: CampaignStore, dataset_root: Path, models_root: Path, poll_s: float = 0.5) -> None:
        self.store, self.dataset_root, self.models_root, self.poll_s = store, dataset_root, models_root, poll_s
        self._loop = BackgroundLoop("campaign", self.step, log)
        self._evaluations: dict[tuple[str, int, str, str], list[ray.ObjectRef]] = {}
        """In-flight evaluations (their parts) by (campaign, round, set, model); recomputed after a restart."""

    def start(self) -> None:
        self._loop.start()

    def stop(self) -> None:
        self._loop.stop()
        for refs in self._evaluations.values():
            for ref in refs:
                ray.cancel(ref, force=True)
        self._evaluations.clear()

    def step(self) -> None:
        row = self.store.next_active()
        if row is None:
            self._loop.wait(self.poll_s)
            return
        if row.cancel_requested:
            self._cancel_work(row)
            self.store.save(row.id, state="cancelled", stop_reason="cancelled", finished_at=utcnow())
            return
        if row.state == "queued":
            row = self.store.save(row.id, state="running")
        try:
            waiting = getattr(self, f"_{row.step}")(row, CampaignSpec.model_validate(row.spec))
        except _CampaignFailed as exc:
            self.store.save(row.id, state="failed", error=str(exc), finished_at=utcnow())
            return
        if waiting:
            self._loop.wait(self.poll_s)

    def _cancel_work(self, row: CampaignRow) -> None:
        """Cancel the round's job and trainings that are still queued or running (what finished stays)."""
        this = row.rounds[row.round] if row.round < len(row.rounds) else {}
        active = (RunState.QUEUED.value, RunState.RUNNING.value)
        for job_id in this.get("job_ids", []):
            if self.store.jobs.get_job(job_id).state in active:
                job = self.store.jobs.request_cancel(job_id)
                Dataset(Path(job.dataset_uri)).mark_cancelled()  # the running shards stop between samples
        for training_id in this.get("training_ids", []):
            if self.store.trainings.get(training_id).state in active:
                self.store.trainings.request_cancel(training_id)

    # -- the four steps; each returns True while it waits on something it started --------------

    def _rounds(self, row: CampaignRow) -> list[dict[str, Any]]:
        rounds = [dict(r) for r in row.rounds]
        while len(rounds) <= row.round:
            rounds.append({"round": len(rounds)})
        return rounds

    def _label(self, row: CampaignRow, spec: CampaignSpec) -> bool:
        rounds, recipe = self._rounds(row), spec.recipe
        this = rounds[row.round]
        if "job_ids" not in this:
            this.setdefault("started_at", utcnow().isoformat())  # saved with the probe's or the jobs' record
            later = row.round > 0
            sizes = recipe.round_samples if later else recipe.first_samples
            kinds = list(sizes)
            focus: list[list[float]] = []
            crash_s: list[float | None] = []
            if later and "task" in kinds and recipe.probe_instances and recipe.focus_share > 0:
                if "probe" not in this:
                    probe = self._evaluate(row, spec, PROBE, [row.best_model_id], round=row.round)
                    if probe is None:
                        return True
                    this["probe"] = {
                        k: probe[0][k]
                        for k in ("instances", "crash_free", "success_true", "failed_plants", "failed_crash_s")
                    }
                    this["evaluation_seconds"] = this.get("evaluation_seconds", 0.0) + probe[0]["seconds"]
                    self.store.save(row.id, rounds=rounds)
                focus = this["probe"]["failed_plants"]
                # a probe recorded before crash times were: its focus runs as the others
                crash_s = this["probe"].get("failed_crash_s", [])
            policy = self.store.trainings.get_model(row.best_model_id).path if later else None
            job_ids = []
            for i, (kind, samples) in enumerate(sizes.items()):
                job = JobSpec(
                    spec.system,
                    samples,
                    shard_size=recipe.shard_size,
                    seed=int(np.random.default_rng([spec.seed, row.round, i]).integers(INT32_MAX)),
                    check_fraction=0.0,
                    sampling=kind,
                    rollout_steps=recipe.rollout_steps if kind == "task" else recipe.run_steps,
                    policy_model=policy if kind in DRIVEN else None,
                    focus_plants=tuple(map(tuple, focus)) if kind == "task" else (),
                    focus_share=recipe.focus_share if kind == "task" and focus else 0.0,
                    focus_crash_s=tuple(crash_s) if kind == "task" else (),
                    whole_task_share=recipe.whole_task_share if kind == "task" else 0.0,
                )
                key = f"campaign-{row.id}-{row.round}-label-{i}"
                job_ids.append(self.store.jobs.create_job(job, str(self.dataset_root), key)[0].id)
            this |= {"job_ids": job_ids, "kind": " + ".join(_kind_name(k, later) for k in kinds)}
            self.store.save(row.id, rounds=rounds)
        jobs = [self.store.jobs.get_job(j) for j in this["job_ids"]]
        if any(job.state in (RunState.QUEUED.value, RunState.RUNNING.value) for job in jobs):
            return True
        for job in jobs:
            if job.state != RunState.SUCCEEDED.value:
                raise _CampaignFailed(f"round {row.round}: synthesis job {job.id} {job.state}: {job.error}")
        this["samples_by_kind"] = {job.sampling: job.samples for job in jobs}
        this["samples"] = sum(job.samples for job in jobs)
        self.store.save(row.id, rounds=rounds, step="train")
        return False

    def _train(self, row: CampaignRow, spec: CampaignSpec) -> bool:
        rounds, recipe = self._rounds(row), spec.recipe
        this = rounds[row.round]
        datasets = [j for r in rounds[: row.round + 1] for j in r["job_ids"]]
        if "training_ids" not in this:
            ids = []
            warm = row.round > 0 and recipe.warm_start is not None
            init_model_id = row.best_model_id if warm else None
            epochs = max(1, round(recipe.epochs * recipe.warm_start)) if warm else recipe.epochs  # type: ignore[operator]
            for seed in range(recipe.seeds):
                settings = TrainingSettings(
                    seed=seed,
                    epochs=epochs,
                    batch_size=recipe.batch_size,
                    sobolev_weight=recipe.sobolev_weight,
                    sensitivity_smoothness=recipe.sensitivity_smoothness,
                    validation_instances=0,
                )
                key = f"campaign-{row.id}-{row.round}-seed{seed}"
                training, _ = self.store.trainings.create(
                    datasets[-1],
                    settings,
                    False,
                    self.models_root,
                    key,
                    also_dataset_ids=datasets[:-1],
                    init_model_id=init_model_id,
                )
                ids.append(training.id)
            this["training_ids"] = ids
            this["init_model_id"] = init_model_id
            self.store.save(row.id, rounds=rounds)
        trainings = [self.store.trainings.get(t) for t in this["training_ids"]]
        if any(t.state in (RunState.QUEUED.value, RunState.RUNNING.value) for t in trainings):
            return True
        models = [t.model_id for t in trainings if t.state == RunState.SUCCEEDED.value and t.model_id]
        if not models:
            raise _CampaignFailed(f"round {row.round}: every training failed: {trainings[0].error}")
        this["model_ids"] = models
        self.store.save(row.id, rounds=rounds, step="select")
        return False

    def _evaluate(
        self, row: CampaignRow, spec: CampaignSpec, which: int, models: list[str], round: int | None = None
    ) -> list[dict] | None:
        """The figures of ``models`` on instance set ``which`` (a probe's: of ``round``), None while
        any is still running. Each model's instances run in as many parts as the cluster has CPUs
        (the figures do not depend on the split: every instance's episodes are deterministic)."""
        recipe = spec.recipe
        n = {SELECTION: recipe.selection_instances, TEST: recipe.test_instances, PROBE: recipe.probe_instances}[which]
        keys = [(row.id, row.round, str(which), m) for m in models]
        for key, model in zip(keys, models, strict=True):
            if key not in self._evaluations:
                parts = max(1, min(n, int(ray.cluster_resources().get("CPU", 1)) // len(models)))
                nominal = recipe.nominal_episodes if which in (SELECTION, TEST) else 0
                path = self.store.trainings.get_model(model).path
                self._evaluations[key] = [
                    evaluation_task.remote(path, spec.seed, which, n, round, part, parts, nominal)
                    for part in range(parts)
                ]
        refs = [ref for k in keys for ref in self._evaluations[k]]
        done, _ = ray.wait(refs, num_returns=len(refs), timeout=self.poll_s)
        if len(done) < len(refs):
            return None
        try:
            parts_of = [ray.get(self._evaluations[k]) for k in keys]
            return [evaluation_figures(p, row.system, spec.seed, which, n, round) for p in parts_of]
        except RayError as exc:
            raise _CampaignFailed(f"round {row.round}: an evaluation failed: {exc}") from None
        finally:
            for k in keys:
                self._evaluations.pop(k, None)

    def _expert(self, row: CampaignRow, spec: CampaignSpec, which: int) -> dict | None:
        """The expert's nominal-plant rewards (:func:`run_expert`) on the noise of set ``which``'s
        nominal episodes (once a campaign, kept in round 0; the episodes run side by side), None
        while any runs."""
        rounds = self._rounds(row)
        name = EXPERT_OF[which]
        if name in rounds[0]:
            return rounds[0][name]
        key = (row.id, 0, name, "")
        if key not in self._evaluations:
            n = spec.recipe.nominal_episodes
            self._evaluations[key] = [expert_task.remote(spec.system, spec.seed, which, j) for j in range(n)]
        refs = self._evaluations[key]
        done, _ = ray.wait(refs, num_returns=len(refs), timeout=self.poll_s)
        if len(done) < len(refs):
            return None
        try:
            episodes = ray.get(self._evaluations.pop(key))
        except RayError as exc:
            raise _CampaignFailed(f"the expert's nominal episodes failed: {exc}") from None
        rounds[0][name] = {
            "expert_nominal_reward": float(np.mean([e["reward"] for e in episodes])),
            "mpc_nominal_reward": float(np.mean([e["mpc_reward"] for e in episodes])),
            "episodes": episodes,
            "seconds": sum(e["seconds"] for e in episodes),
        }
        self.store.save(row.id, rounds=rounds)
        return rounds[0][name]

    def _select(self, row: CampaignRow, spec: CampaignSpec) -> bool:
        rounds = self._rounds(row)
        this = rounds[row.round]
        expert = self._expert(row, spec, SELECTION) if spec.targets.nominal_margin is not None else {}
        figures = self._evaluate(row, spec, SELECTION, this["model_ids"])
        if figures is None or expert is None:
            return True
        rounds = self._rounds(self.store.get(row.id))
        this = rounds[row.round]
        reference = {k: expert[k] for k in ("expert_nominal_reward", "mpc_nominal_reward") if k in expert}
        figures = [f | reference for f in figures]
        scores = [selection_score(f, spec.targets) for f in figures]
        chosen = int(np.argmax(scores))
        this |= {
            "selection": {m: f | {"score": c} for m, f, c in zip(this["model_ids"], figures, scores, strict=True)},
            "model_id": this["model_ids"][chosen],
            "selection_score": scores[chosen],
            "evaluation_seconds": this.get("evaluation_seconds", 0.0)
            + sum(f["seconds"] for f in figures)
            + (expert.get("seconds", 0.0) if row.round == 0 else 0.0),
        }
        self.store.save(row.id, rounds=rounds, step="test")
        return False

    def _test(self, row: CampaignRow, spec: CampaignSpec) -> bool:
        rounds = self._rounds(row)
        this = rounds[row.round]
        expert = self._expert(row, spec, TEST)
        figures = self._evaluate(row, spec, TEST, [this["model_id"]])
        if figures is None or expert is None:
            return True
        rounds = self._rounds(self.store.get(row.id))
        this = rounds[row.round]
        this["test"] = {
            **figures[0],
            "expert_nominal_reward": expert["expert_nominal_reward"],
            "mpc_nominal_reward": expert.get("mpc_nominal_reward"),  # absent from campaigns before it
        }
        this["evaluation_seconds"] += figures[0]["seconds"] + (expert["seconds"] if row.round == 0 else 0.0)
        previous = [r["selection_score"] for r in rounds[: row.round]]
        improved = not previous or this["selection_score"] > max(previous)
        best = this["model_id"] if improved else row.best_model_id
        row = self.store.save(row.id, rounds=rounds, best_model_id=best)
        this["core_hours"] = self.store.spent_core_hours(row)
        this["wall_s"] = (utcnow() - datetime.fromisoformat(this["started_at"])).total_seconds()
        this["samples_total"] = sum(r.get("samples", 0) for r in rounds)
        stop = self._stop_reason(spec, rounds, improved)
        if stop is None:
            self.store.save(row.id, rounds=rounds, round=row.round + 1, step="label")
        else:
            state = "succeeded" if stop == "targets met" else "stopped"
            self.store.save(row.id, rounds=rounds, state=state, stop_reason=stop, finished_at=utcnow())
        return False

    @staticmethod
    def _stop_reason(spec: CampaignSpec, rounds: list[dict], improved: bool) -> str | None:
        this, budget = rounds[-1], spec.budget
        if improved and targets_met(this["test"], spec.targets):
            return "targets met"
        if len(rounds) >= budget.max_rounds:
            return f"{budget.max_rounds} rounds"
        if this["core_hours"] >= budget.core_hours:
            return f"budget of {budget.core_hours:g} core-hours spent"
        if this["samples_total"] + sum(spec.recipe.round_samples.values()) > budget.max_samples:
            return f"budget of {budget.max_samples} samples spent"
        recent = [r["selection_score"] for r in rounds]
        if len(recent) >= 3 and max(recent[-2:]) <= max(recent[:-2]):
            return "two rounds in a row without improvement"
        return None


def _kind_name(sampling: str, later: bool) -> str:
    """What a round's job labels, in words (the dashboard's and the CLI's)."""
    driver = "policy" if later and sampling in DRIVEN else "expert"
    return {
        "task": f"{driver} task runs" + (" (DAgger)" if driver == "policy" else ""),
        "policy": "policy runs from random states (DAgger)",
        "closed_loop": "expert runs from random states",
        "uniform": "uniform states",
    }[sampling]


class _CampaignFailed(PaampcError):
    """A step cannot go on (a job or every training failed): the campaign fails with the reason."""
