"""What a robot (or a person at a terminal) needs: the tuning client over HTTP and the numpy policy evaluator.

from api.client import TuningClient, load_policy
policy = load_policy("MODEL_DIR")
client = TuningClient.create_study("http://127.0.0.1:8000", "cartpole", client_id="robot-1")
# or, on a study that exists: TuningClient("http://127.0.0.1:8000", study_id="...", client_id="robot-1")
client.add_trial({"M": 0.5, "m_add": 0.1}, 0.7)   # a θ tried by hand, told as if it had been asked
while True:
    trial = client.ask()
    reward = run_episode_on_the_robot(lambda s: policy(s, trial.theta))
    client.tell(trial.trial_id, reward)           # or client.tell_failed(trial.trial_id, "fell")
best = client.best()                              # the told trial with the highest reward
"""

from __future__ import annotations

import logging
import random
import re
import time
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from email.utils import parsedate_to_datetime
from pathlib import Path
from typing import Any

import httpx

from workers.errors import InvalidInputError, PaampcError, ServiceUnavailableError
from workers.model_card import card_from_json, load_model_card
from workers.policy import AmpcPolicy

log = logging.getLogger("paampc.client")


def load_policy(path: str | Path) -> AmpcPolicy:
    """The numpy evaluator of the model at ``path`` (directory with model.json, or the file);
    :class:`workers.model_card.ModelError` for one that cannot be read."""
    return AmpcPolicy(load_model_card(path))


@dataclass(frozen=True)
class Trial:
    """A θ to run: what ask answers."""

    trial_id: int
    theta: dict[str, float]


@dataclass(frozen=True)
class TrialRecord(Trial):
    """A trial as the service stores it (api.schemas.TrialOut)."""

    status: str
    """pending | completed | failed | abandoned"""
    reward: float | None
    """the measured reward, or the study's failure reward for a crash; None while untold"""
    failure_reason: str | None
    client_id: str
    robot_id: str
    """the robot that ran it (the client, unless it asked for several robots)"""

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> TrialRecord:
        return cls(
            trial_id=int(data["trial_id"]),
            theta=dict(data["theta"]),
            status=str(data["status"]),
            reward=data["reward"],
            failure_reason=data["failure_reason"],
            client_id=str(data["client_id"]),
            robot_id=str(data.get("robot_id", data["client_id"])),  # a service from before batches
        )


class TuningError(PaampcError):
    """The service refused a request (4xx), still failed (429, 5xx) after the retries, or what
    answered was not the service (a proxy's HTML page).

    Attributes:
        status: the HTTP status; body: the problem the service sent (see api.errors), or its
        text where it was not JSON; retryable: whether a later try may pass (429, 5xx).
    """

    def __init__(self, status: int, body: object) -> None:
        super().__init__(f"HTTP {status}: {_describe(body)}")
        self.status = status
        self.body = body
        # a refusal stays a refusal; an overloaded or failing server may pass later
        self.retryable = status == 429 or status >= 500


_HTML = re.compile(r"<\s*(!doctype\s+html|html|head|body|title)\b", re.IGNORECASE)
_HEADING = re.compile(r"<(title|h1)[^>]*>(.*?)</\1\s*>", re.IGNORECASE | re.DOTALL)
_TAG = re.compile(r"<[^>]+>")


def _one_line(text: str, limit: int = 200) -> str:
    line = " ".join(text.split())
    return line if len(line) <= limit else line[: limit - 1] + "…"


def _describe(body: object) -> str:
    """What the service said, in one line: its problem body (api.schemas.Problem: title, detail,
    errors ``[{field, reason}]``); an HTML page (a proxy, a login page) by its title; any other
    text as it is."""
    if isinstance(body, dict) and "title" in body:
        fields = "; ".join(
            f"{e['field']}: {e['reason']}" if e.get("field") else str(e.get("reason")) for e in body.get("errors") or []
        )
        return f"{body['title']}: {fields or body.get('detail', '')}"
    text = str(body)
    if _HTML.search(text):
        heading = _HEADING.search(text)
        summary = _TAG.sub(" ", heading.group(2) if heading else text)
        return "an HTML page, not an answer of the paampc API (a proxy in front of it, or the wrong URL?): " + (
            _one_line(summary) or "untitled"
        )
    return _one_line(text)


def _body(res: httpx.Response) -> object:
    """The parsed JSON of ``res``, else its text (a proxy in front of the service may answer in HTML)."""
    try:
        return res.json()
    except ValueError:
        return res.text


def retry_after_s(value: str | None, now: datetime | None = None) -> float | None:
    """The wait a ``Retry-After`` header asks for, in seconds (delta-seconds or an HTTP-date, never
    below 0); None without one, or for one that cannot be read."""
    if value is None:
        return None
    value = value.strip()
    if value.isdigit():
        return float(value)
    try:
        when = parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        return None
    return max(0.0, (when - (now or datetime.now(UTC))).total_seconds())


@dataclass(frozen=True)
class RetryPolicy:
    """How a client retries connection errors, 429 and 5xx: at most ``retries`` more tries, the
    n-th (from 0) after a wait drawn uniformly from [0, min(max_wait_s, backoff_s·2ⁿ)] ("full
    jitter", so robots turned away together come back apart). A ``Retry-After`` of the answer is
    honoured: the wait is at least what it asks, plus that jitter, at most ``max_wait_s``; one that
    asks for more than ``max_wait_s`` ends the retries at once."""

    retries: int = 6
    backoff_s: float = 0.2
    max_wait_s: float = 30.0

    def wait_s(self, attempt: int, retry_after: float | None) -> float | None:
        """The wait before try ``attempt + 1``, or None where no retry is to be made."""
        if attempt >= self.retries or (retry_after is not None and retry_after > self.max_wait_s):
            return None
        jitter = random.uniform(0.0, min(self.max_wait_s, self.backoff_s * 2**attempt))
        return min(self.max_wait_s, (retry_after or 0.0) + jitter)


def _retried(status: int) -> bool:
    return status == 429 or status >= 500


class _Http:
    """Requests to one service's /api/v1 under a :class:`RetryPolicy`; JSON in, JSON out."""

    def __init__(self, base_url: str, token: str | None, retry: RetryPolicy, timeout_s: float) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.base_url = base_url
        self.retry = retry
        self._client = httpx.Client(base_url=base_url.rstrip("/") + "/api/v1", headers=headers, timeout=timeout_s)

    def close(self) -> None:
        self._client.close()

    def __enter__(self) -> _Http:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def request(
        self,
        method: str,
        path: str,
        body: dict | None = None,
        params: dict | None = None,
        headers: dict[str, str] | None = None,
    ) -> Any:
        """The JSON the service answered; :class:`TuningError` for an error answer or one that is not
        JSON, :class:`ServiceUnavailableError` when it could not be reached after the retries."""
        attempt = 0
        while True:
            try:
                res = self._client.request(method, path, json=body, params=params, headers=headers)
            except httpx.TransportError as exc:
                wait = self.retry.wait_s(attempt, None)
                if wait is None:
                    raise ServiceUnavailableError("tuning service", self.base_url, _transport_reason(exc)) from None
                why = _transport_reason(exc)
            else:
                if res.is_success:
                    parsed = _body(res)
                    if isinstance(parsed, str):  # a 2xx that is not the API's JSON: a proxy's page
                        raise TuningError(res.status_code, parsed)
                    return parsed
                if not _retried(res.status_code):
                    raise TuningError(res.status_code, _body(res))
                wait = self.retry.wait_s(attempt, retry_after_s(res.headers.get("retry-after")))
                if wait is None:
                    raise TuningError(res.status_code, _body(res))
                why = f"HTTP {res.status_code}"
            attempt += 1
            log.info(  # INFO: a robot's loop sees it where it logs; a CLI error stays one line
                "%s %s: %s; try %d of %d in %.3f s", method, path, why, attempt + 1, self.retry.retries + 1, wait
            )
            time.sleep(wait)


class TuningClient:
    """One client of one study: open it (:meth:`create_study`), ask/tell, tell θ tried by hand
    (:meth:`add_trial`), read the trials and the best one, close it.

    Connection errors, 429 and 5xx answers are retried as its :class:`RetryPolicy` says (with
    ``Retry-After`` honoured); after the last try a connection error is a
    :class:`ServiceUnavailableError`, an error answer a :class:`TuningError` with the server's
    problem (a 4xx is one at once). Every write is safe to retry: a tell and an added trial carry
    a request id fixed before the first try, a new study an Idempotency-Key, so a retry of one that
    did reach the service is a no-op there: a reward is never counted twice.
    """

    def __init__(
        self,
        base_url: str,
        study_id: str,
        client_id: str,
        token: str | None = None,
        retry: RetryPolicy | None = None,
        timeout_s: float = 30.0,
    ) -> None:
        self.base_url = base_url
        self.study_id = study_id
        self.client_id = client_id
        self._http = _Http(base_url, token, retry or RetryPolicy(), timeout_s)

    @classmethod
    def create_study(
        cls,
        base_url: str,
        system: str,
        client_id: str,
        *,
        token: str | None = None,
        retry: RetryPolicy | None = None,
        timeout_s: float = 30.0,
        **study: Any,
    ) -> TuningClient:
        """Open a study of ``system`` (POST /studies) and return a client on it. ``study``: the other
        fields of a study (api.schemas.StudyCreate: model_id, parameters, strategy, seed,
        failure_reward, …), sent as given; the service names a wrong one (422)."""
        with _Http(base_url, token, retry or RetryPolicy(), timeout_s) as http:
            created = http.request(
                "POST", "/studies", {"system": system, **study}, headers={"Idempotency-Key": uuid.uuid4().hex}
            )
        return cls(base_url, created["id"], client_id, token=token, retry=retry, timeout_s=timeout_s)

    def close(self) -> None:
        """Close the HTTP connections (the study stays open: see :meth:`close_study`)."""
        self._http.close()

    def __enter__(self) -> TuningClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def study(self) -> dict[str, Any]:
        """The study as the service describes it (GET /studies/{id}: api.schemas.StudyOut)."""
        return self._http.request("GET", f"/studies/{self.study_id}")

    def study_policy(self) -> tuple[str, AmpcPolicy]:
        """(model id, policy) the study tunes, fetched from the service: the study's ``model_id``,
        else the service's shipped model of the study's system; :class:`TuningError` (404) if it
        has neither."""
        study = self.study()
        model_id = study.get("model_id")
        if model_id is None:
            page = self._http.request("GET", "/models", params={"limit": 500})
            shipped = [m["id"] for m in page["items"] if m["shipped"] and m["system"] == study["system"]]
            if not shipped:
                reason = f"study {self.study_id} names no model and no {study['system']} model is shipped"
                raise TuningError(404, reason)
            model_id = shipped[0]
        return model_id, AmpcPolicy(card_from_json(self._http.request("GET", f"/models/{model_id}/artifacts/json")))

    def ask(self) -> Trial:
        """The θ to run next (the same trial again until it is told)."""
        data = self._http.request("POST", f"/studies/{self.study_id}/ask", {"client_id": self.client_id})
        return Trial(int(data["trial_id"]), dict(data["theta"]))

    def ask_batch(self, robots: Sequence[str]) -> dict[str, Trial]:
        """θ for each of this client's ``robots`` (distinct ids, at most 64) from one ask: robot →
        its trial. A robot keeps its pending trial until it is told, so asking again for all
        robots after some told tops up only those; the new θ come from one GP fit."""
        body = {"client_id": self.client_id, "robots": list(robots)}
        data = self._http.request("POST", f"/studies/{self.study_id}/ask", body)
        return {str(t["robot_id"]): Trial(int(t["trial_id"]), dict(t["theta"])) for t in data["trials"]}

    def tell(self, trial_id: int, reward: float) -> TrialRecord:
        """Record the reward of the episode that ran ``trial_id``."""
        body = {"reward": float(reward), "request_id": uuid.uuid4().hex}
        return TrialRecord.from_json(
            self._http.request("POST", f"/studies/{self.study_id}/trials/{trial_id}/tell", body)
        )

    def tell_failed(self, trial_id: int, reason: str) -> TrialRecord:
        """Record that the episode of ``trial_id`` crashed (the study's failure reward counts)."""
        body = {"failed": True, "reason": reason, "request_id": uuid.uuid4().hex}
        return TrialRecord.from_json(
            self._http.request("POST", f"/studies/{self.study_id}/trials/{trial_id}/tell", body)
        )

    def add_trial(
        self,
        theta: Mapping[str, float],
        reward: float | None = None,
        *,
        failed: bool = False,
        reason: str | None = None,
    ) -> TrialRecord:
        """Tell a θ tried by hand (not asked for) with its ``reward``, or ``failed=True`` and a
        ``reason`` for a crash: the study counts it like an asked trial (POST /studies/{id}/trials).
        θ names every tuned parameter within its bounds, else :class:`TuningError` (422)."""
        if failed == (reward is not None):
            raise InvalidInputError("reward", "give the episode's reward, or failed=True for a crash: one of them")
        body: dict[str, Any] = {
            "theta": {name: float(value) for name, value in theta.items()},
            "client_id": self.client_id,
            "request_id": uuid.uuid4().hex,
        }
        body.update({"failed": True, "reason": reason} if failed else {"reward": float(reward)})  # type: ignore[arg-type]
        return TrialRecord.from_json(self._http.request("POST", f"/studies/{self.study_id}/trials", body))

    def trials(self) -> list[TrialRecord]:
        """Every trial of the study, in the order they were asked or added."""
        return [TrialRecord.from_json(t) for t in self.study()["trials"]]

    def best(self) -> TrialRecord | None:
        """The told trial with the highest reward (its θ is the best found); None before any tell."""
        study = self.study()
        if study["best"] is None:
            return None
        (best,) = [t for t in study["trials"] if t["trial_id"] == study["best"]["trial_id"]]
        return TrialRecord.from_json(best)

    def close_study(self) -> dict[str, Any]:
        """Close the study: pending trials are abandoned, no more are asked or added (409)."""
        return self._http.request("POST", f"/studies/{self.study_id}/close")


class CampaignClient:
    """The campaigns of one service: start one, read where it is."""

    def __init__(self, base_url: str, token: str | None = None, retry: RetryPolicy | None = None) -> None:
        self._http = _Http(base_url, token, retry or RetryPolicy(), 30.0)

    def start(self, body: dict[str, Any], idempotency_key: str | None = None) -> dict[str, Any]:
        """Queue a campaign (``POST /campaigns``, the fields of CampaignCreate)."""
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else None
        return self._http.request("POST", "/campaigns", body, headers=headers)

    def get(self, campaign_id: str) -> dict[str, Any]:
        return self._http.request("GET", f"/campaigns/{campaign_id}")

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> CampaignClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _transport_reason(exc: httpx.TransportError) -> str:
    # httpx's timeouts often carry no text; a refused connection carries the OS's words
    if isinstance(exc, httpx.TimeoutException):
        return f"no answer in time ({type(exc).__name__})"
    return str(exc) or type(exc).__name__


__all__ = ["AmpcPolicy", "RetryPolicy", "Trial", "TrialRecord", "TuningClient", "TuningError", "load_policy"]
