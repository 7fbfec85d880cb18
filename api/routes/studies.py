"""Studies: the ask/tell endpoints robots use, and the study's state for people."""

from __future__ import annotations

import csv
import io
from typing import Annotated

from fastapi import APIRouter, Depends, Request, Response
from fastapi.responses import PlainTextResponse
from sqlalchemy import Row

from api.errors import problems
from api.routes import Id, IdempotencyKey, Limit, Number, Offset, Service, conditional, link, not_modified, repeated
from api.schemas import (
    AddTrialFailed,
    AddTrialIn,
    AskedTrial,
    AskIn,
    AskOut,
    BestOut,
    Page,
    StudyCreate,
    StudyOut,
    StudySummaryOut,
    TellFailed,
    TellIn,
    TrialOut,
)
from api.schemas.studies import CrashBudgetOut
from services.models import StudyRow, TrialRow
from services.suggestions import turbo_settings
from services.tuning import TuningEngine
from workers.systems import get_system
from workers.turbo import TurboSettings

router = APIRouter(prefix="/studies", tags=["studies"])
robot_router = APIRouter(prefix="/studies", tags=["studies"])
"""ask and tell: the operations a robot token of the study may call (api.auth)."""


def engine(request: Request) -> TuningEngine:
    return request.app.state.service.tuning


Engine = Annotated[TuningEngine, Depends(engine)]


def trial_out(t: TrialRow | Row) -> TrialOut:
    """A trial (an ORM row, or a row of TuningEngine.TRIAL_VIEW) as the API shows it."""
    return TrialOut.of(t, trial_id=t.number)


def study_summary(study: StudyRow) -> StudySummaryOut:
    """From the counts the study keeps: no trial is read."""
    return StudySummaryOut.of(study, trials=study.n_trials, told=study.n_told, failed=study.n_failed)


def crash_budget(study: StudyRow, settings: TurboSettings) -> CrashBudgetOut | None:
    """The study's crash budget from its settings and its count of crashes (no trial is read)."""
    if settings.max_crashes is None:
        return None
    return CrashBudgetOut(
        max_crashes=settings.max_crashes,
        crashes=study.n_failed,
        left=max(0, settings.max_crashes - study.n_failed),
        spent=settings.crash_budget_spent(study.n_failed),
    )


def study_out(eng: TuningEngine, study: StudyRow) -> StudyOut:
    trials = eng.trial_view(study.id)
    best = None if study.best_number is None else trials[study.best_number]
    system = get_system(study.system)
    settings = turbo_settings(study)
    return StudyOut.of(
        study,
        settings=settings.model_dump(),
        nominal={p.name: p.nominal for p in system.parameters},
        trust_region=study.turbo_state,
        crash_budget=crash_budget(study, settings),
        warm_start=(study.warm_start or {}).get("studies", []),
        source_trials=len((study.warm_start or {}).get("y", [])),
        best=None if best is None else BestOut.of(best, trial_id=best.number),
        trials=[trial_out(t) for t in trials],
    )


@router.post(
    "",
    status_code=201,
    response_model=StudyOut,
    responses={
        201: {
            "links": {
                **link("getStudy", study_id="$response.body#/id"),
                **link("ask", study_id="$response.body#/id"),
                **link("addTrial", study_id="$response.body#/id"),
            }
        },
        **repeated(StudyOut),
        **problems(404, 409),
    },
)
def create_study(
    body: StudyCreate,
    eng: Engine,
    service: Service,
    response: Response,
    idempotency_key: IdempotencyKey = None,
) -> StudyOut:
    """Open a study. With an ``Idempotency-Key`` a repeat returns the first study (200), the key
    with another body 409; a model_id that names no model 404, a model of another system 422."""
    if body.model_id is not None:
        service.model_of(body.model_id, body.system, "model_id")
    study, created = eng.create_study(body.store_spec(), idempotency_key)
    if not created:
        response.status_code = 200
    return study_out(eng, study)


@router.get("", response_model=Page[StudySummaryOut])
def list_studies(eng: Engine, limit: Limit = 50, offset: Offset = 0) -> Page[StudySummaryOut]:
    """Studies, newest first, with their trial counts and best reward."""
    rows, total = eng.list_studies(limit, offset)
    return Page(items=[study_summary(r) for r in rows], total=total, limit=limit, offset=offset)


@router.get("/{study_id}", response_model=StudyOut, responses={**not_modified(), **problems(404)})
def get_study(study_id: Id, eng: Engine, request: Request) -> Response:
    """A study with every trial, the best one and the trust region. The answer carries an
    ``ETag``; with ``If-None-Match`` naming it, an unchanged study answers 304."""
    return conditional(request, study_out(eng, eng.get_study(study_id)))


@robot_router.post(
    "/{study_id}/ask",
    response_model=AskOut,
    responses={
        200: {"links": link("tell", study_id="$request.path.study_id", trial_id="$response.body#/trial_id")},
        **problems(404, 409),
    },
)
def ask(study_id: Id, body: AskIn, eng: Engine) -> AskOut:
    """θ for the next episode of each robot asked for (``q``, default 1; ``robots`` names them):
    a robot's pending trial from this client again if it has one (lease renewed), else a new
    trial. The new trials of one ask come from one GP fit (batch Thompson sampling), with
    distinct θ; they are stored before the answer, so a retried ask returns the same batch. The
    answer's trial_id and theta are the first robot's, ``trials`` holds every robot's. A q that
    does not match the robots, or a robot named twice, gives 422; a closed study 409."""
    batch = eng.ask_batch(study_id, body.client_id, body.robot_ids())
    trials = [AskedTrial.of(t, trial_id=t.number) for t in batch]
    return AskOut(**trials[0].model_dump(), trials=trials)


@robot_router.post("/{study_id}/trials/{trial_id}/tell", response_model=TrialOut, responses=problems(404, 409))
def tell(study_id: Id, trial_id: Number, body: TellIn, eng: Engine) -> TrialOut:
    """Record the episode's reward or crash; a repeat (same request id or value) is a no-op.
    A different value for a told trial gives 409, and so does a tell later than lease_s +
    grace_s after the trial's last ask, or on a closed study (its best stays what it was)."""
    failed = isinstance(body, TellFailed)
    reward = None if failed else body.reward
    t = eng.tell(study_id, trial_id, reward, failed, body.reason if failed else None, body.request_id)
    return trial_out(t)


@router.post(
    "/{study_id}/trials",
    status_code=201,
    response_model=TrialOut,
    responses={
        201: {"links": link("getStudy", study_id="$request.path.study_id")},
        200: {"model": TrialOut, "description": "a repeat of the request_id: the first trial"},
        **problems(404, 409),
    },
)
def add_trial(study_id: Id, body: AddTrialIn, eng: Engine, response: Response) -> TrialOut:
    """Tell a θ tried by hand (outside ask/tell) with its reward or crash: a told trial that
    TuRBO counts like an asked one. A θ that misses a tuned parameter, names another or leaves
    the bounds gives 422; a closed study 409; a repeat of the request_id the first trial (200)."""
    failed = isinstance(body, AddTrialFailed)
    trial, created = eng.add_trial(
        study_id,
        body.theta,
        None if failed else body.reward,
        failed,
        body.reason if failed else None,
        body.client_id,
        body.request_id,
    )
    if not created:
        response.status_code = 200
    return trial_out(trial)


@router.post("/{study_id}/close", response_model=StudyOut, responses=problems(404))
def close_study(study_id: Id, eng: Engine) -> StudyOut:
    """Close the study: pending trials are abandoned, no more are asked."""
    return study_out(eng, eng.close_study(study_id))


@router.get("/{study_id}/trials", response_model=Page[TrialOut], responses=problems(404))
def list_trials(study_id: Id, eng: Engine, limit: Limit = 50, offset: Offset = 0) -> Page[TrialOut]:
    """The study's trials, newest first, a page at a time: an answer of bounded size, where
    ``GET /studies/{id}`` carries every trial (562 kB at 1,000 trials of a wheelbot study)."""
    rows, total = eng.trial_page(study_id, limit, offset)
    return Page(items=[trial_out(t) for t in rows], total=total, limit=limit, offset=offset)


@router.get(
    "/{study_id}/trials.csv",
    response_class=PlainTextResponse,
    responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}, **problems(404)},
)
def get_trials_csv(study_id: Id, eng: Engine) -> str:
    """Every trial as CSV: id, status, reward, client, one column per parameter, failure reason,
    robot. A text cell a client chose that a spreadsheet would read as a formula (starting with
    =, +, -, @, tab or carriage return) starts with a single quote (OWASP's CSV injection rule)."""
    study = eng.get_study(study_id)
    names = [p["name"] for p in study.parameters]
    buf = io.StringIO()
    w = csv.writer(buf)
    # robot_id last: the columns before it stay where existing readers expect them
    w.writerow(["trial_id", "status", "reward", "client_id", *names, "failure_reason", "robot_id"])
    for t in eng.trials(study_id):
        theta = (t.theta[n] for n in names)
        client, reason, robot = (_cell(text) for text in (t.client_id, t.failure_reason or "", t.robot_id))
        w.writerow([t.number, t.status, t.reward, client, *theta, reason, robot])
    return buf.getvalue()


FORMULA_LEADS = ("=", "+", "-", "@", "\t", "\r")


def _cell(text: str) -> str:
    # only the cells of clients' text: the numbers written here are no formulas, and a quote
    # before a negative reward would make it text
    return "'" + text if text.startswith(FORMULA_LEADS) else text
