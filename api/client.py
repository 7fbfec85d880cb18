"""What a robot needs: the tuning client (ask/tell over HTTP) and the numpy policy evaluator.

from api.client import TuningClient, load_policy
policy = load_policy("MODEL_DIR")
client = TuningClient("http://127.0.0.1:8000", study_id="...", client_id="robot-1")
while True:
    trial = client.ask()
    reward = run_episode_on_the_robot(lambda s: policy(s, trial.theta))
    client.tell(trial.trial_id, reward)           # or client.tell_failed(trial.trial_id, "fell")
"""

from __future__ import annotations

import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import httpx

from workers.errors import PaampcError, ServiceUnavailableError
from workers.model_card import card_from_json, load_model_card
from workers.policy import AmpcPolicy


def load_policy(path: str | Path) -> AmpcPolicy:
    """The numpy evaluator of the model at ``path`` (directory with model.json, or the file);
    :class:`workers.model_card.ModelError` for one that cannot be read."""
    return AmpcPolicy(load_model_card(path))


@dataclass(frozen=True)
class Trial:
    trial_id: int
    theta: dict[str, float]


class TuningError(PaampcError):
    """The service refused a request (4xx), or still failed (5xx) after the retries.

    Attributes:
        status: the HTTP status; body: the problem the service sent (see api.errors), or its
        text where it was not JSON.
    """

    def __init__(self, status: int, body: object) -> None:
        super().__init__(f"HTTP {status}: {_describe(body)}")
        self.status = status
        self.body = body
        # a refusal stays a refusal; a server error may pass
        self.retryable = status >= 500


def _describe(body: object) -> str:
    """The service's problem body (api.schemas.Problem: title, detail, errors ``[{field, reason}]``)
    in one line, so that the CLI can show what the server said without a dict repr; any other
    body (a proxy's page) as its text."""
    if not isinstance(body, dict) or "title" not in body:
        return " ".join(str(body).split())
    fields = "; ".join(
        f"{e['field']}: {e['reason']}" if e.get("field") else str(e.get("reason")) for e in body.get("errors") or []
    )
    return f"{body['title']}: {fields or body.get('detail', '')}"


def _error_body(res: httpx.Response) -> object:
    # a proxy in front of the service may answer in HTML: keep its text rather than fail on it
    try:
        return res.json()
    except ValueError:
        return res.text


class TuningClient:
    """ask/tell for one robot on one study.

    Connection errors and 5xx answers are retried with exponential backoff; after the last try a
    connection error is a :class:`ServiceUnavailableError`, a 5xx a :class:`TuningError` with the
    server's error body (a 4xx is one at once). Every tell carries a
    request id fixed before the first try, so a retry of a tell that did reach the service is a
    no-op there: a reward is never counted twice.
    """

    def __init__(
        self,
        base_url: str,
        study_id: str,
        client_id: str,
        token: str | None = None,
        retries: int = 6,
        backoff_s: float = 0.2,
        timeout_s: float = 30.0,
    ) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.base_url = base_url
        self._http = httpx.Client(base_url=base_url.rstrip("/") + "/api/v1", headers=headers, timeout=timeout_s)
        self.study_id = study_id
        self.client_id = client_id
        self.retries = retries
        self.backoff_s = backoff_s

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> TuningClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _request(self, method: str, path: str, body: dict | None = None, params: dict | None = None) -> dict:
        delay = self.backoff_s
        for attempt in range(self.retries + 1):
            try:
                res = self._http.request(method, path, json=body, params=params)
            except httpx.TransportError as exc:
                if attempt == self.retries:
                    raise ServiceUnavailableError("tuning service", self.base_url, _transport_reason(exc)) from None
            else:
                if res.status_code < 500:
                    if res.status_code >= 400:
                        raise TuningError(res.status_code, _error_body(res))
                    return res.json()
                if attempt == self.retries:
                    raise TuningError(res.status_code, _error_body(res))
            time.sleep(delay)
            delay *= 2
        raise AssertionError("unreachable")

    def _post(self, path: str, body: dict) -> dict:
        return self._request("POST", path, body)

    def study(self) -> dict:
        """The study as the service describes it (GET /studies/{id})."""
        return self._request("GET", f"/studies/{self.study_id}")

    def study_policy(self) -> tuple[str, AmpcPolicy]:
        """(model id, policy) the study tunes, fetched from the service: the study's ``model_id``,
        else the service's shipped model of the study's system; :class:`TuningError` (404) if it
        has neither."""
        study = self.study()
        model_id = study.get("model_id")
        if model_id is None:
            page = self._request("GET", "/models", params={"limit": 500})
            shipped = [m["id"] for m in page["items"] if m["shipped"] and m["system"] == study["system"]]
            if not shipped:
                reason = f"study {self.study_id} names no model and no {study['system']} model is shipped"
                raise TuningError(404, reason)
            model_id = shipped[0]
        return model_id, AmpcPolicy(card_from_json(self._request("GET", f"/models/{model_id}/artifacts/json")))

    def ask(self) -> Trial:
        """The θ to run next (the same trial again until it is told)."""
        data = self._post(f"/studies/{self.study_id}/ask", {"client_id": self.client_id})
        return Trial(int(data["trial_id"]), dict(data["theta"]))

    def tell(self, trial_id: int, reward: float) -> dict:
        body = {"reward": float(reward), "request_id": uuid.uuid4().hex}
        return self._post(f"/studies/{self.study_id}/trials/{trial_id}/tell", body)

    def tell_failed(self, trial_id: int, reason: str) -> dict:
        body = {"failed": True, "reason": reason, "request_id": uuid.uuid4().hex}
        return self._post(f"/studies/{self.study_id}/trials/{trial_id}/tell", body)


def _transport_reason(exc: httpx.TransportError) -> str:
    # httpx's timeouts often carry no text; a refused connection carries the OS's words
    if isinstance(exc, httpx.TimeoutException):
        return f"no answer in time ({type(exc).__name__})"
    return str(exc) or type(exc).__name__


__all__ = ["AmpcPolicy", "Trial", "TuningClient", "TuningError", "load_policy"]
