"""The shape of the REST contract: every list answers with one page envelope, and every study
operation has a typed response in the OpenAPI document (what a generated client is built from)."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from api.app import create_app
from services.service import ServiceSettings, SynthesisService

LISTS = ["/api/v1/jobs", "/api/v1/models", "/api/v1/studies", "/api/v1/trainings"]
ENVELOPE = {"items", "total", "limit", "offset"}


@pytest.fixture(scope="module")
def openapi() -> dict:
    return create_app().openapi()


def _success_schema(operation: dict) -> dict:
    (code,) = [c for c in operation["responses"] if c.startswith("2")]
    return operation["responses"][code]["content"]["application/json"]["schema"]


def _component(openapi: dict, schema: dict) -> dict:
    return openapi["components"]["schemas"][schema["$ref"].rsplit("/", 1)[1]]


def test_every_paged_list_is_documented_as_the_one_envelope(openapi):
    paged = sorted(
        path
        for path, ops in openapi["paths"].items()
        if "get" in ops and {"limit", "offset"} <= {p["name"] for p in ops["get"].get("parameters", [])}
    )
    assert paged == LISTS
    for path in paged:
        page = _component(openapi, _success_schema(openapi["paths"][path]["get"]))
        assert set(page["properties"]) == ENVELOPE and set(page["required"]) == ENVELOPE, path
        assert "$ref" in page["properties"]["items"]["items"], f"{path}: untyped items"


def test_every_study_operation_has_a_typed_response(openapi):
    studies = {path: ops for path, ops in openapi["paths"].items() if path.startswith("/api/v1/studies")}
    for path, ops in studies.items():
        for method, operation in ops.items():
            if path.endswith(".csv"):
                continue  # text/csv for spreadsheets
            schema = _success_schema(operation)
            assert "$ref" in schema, f"{method.upper()} {path} answers an untyped body"
            assert _component(openapi, schema)["properties"], f"{method.upper()} {path}"


@pytest.fixture(scope="module")
def client(ray_cluster, tmp_path_factory):
    service = SynthesisService(ServiceSettings(data_dir=tmp_path_factory.mktemp("contract"), max_in_flight=1))
    with TestClient(create_app(service=service)) as c:
        yield c
    service.close()


@pytest.mark.parametrize("path", LISTS)
def test_every_list_answers_with_the_envelope(client, path):
    client.post(
        "/api/v1/studies", json={"system": "cartpole", "strategy": "sobol"}, headers={"Idempotency-Key": "one-study"}
    )
    page = client.get(path, params={"limit": 1, "offset": 0}).json()
    assert set(page) == ENVELOPE and (page["limit"], page["offset"]) == (1, 0)
    assert len(page["items"]) == min(1, page["total"])


PROBLEM_KEYS = {"type", "title", "status", "detail", "errors"}


def test_every_error_response_is_documented_as_a_problem(openapi):
    for path, ops in openapi["paths"].items():
        for method, operation in ops.items():
            for status, response in operation["responses"].items():
                if status[0] in "45":
                    assert set(response["content"]) == {"application/problem+json"}, (method, path, status)
    assert "HTTPValidationError" not in openapi["components"]["schemas"]


@pytest.fixture(scope="module")
def guarded(tmp_path_factory):
    """An app with auth on and no scheduler: refusals only, nothing runs."""
    service = SynthesisService(ServiceSettings(data_dir=tmp_path_factory.mktemp("problems")), start_scheduler=False)
    with TestClient(create_app(service=service, auth_required=True)) as c:
        _, admin = service.tokens.create("admin", "contract")
        c.headers["Authorization"] = f"Bearer {admin}"
        yield c, service
    service.close()


def _problem(res, status: int) -> dict:
    assert res.status_code == status, res.text
    assert res.headers["content-type"] == "application/problem+json"
    body = res.json()
    assert set(body) == PROBLEM_KEYS and body["status"] == status and body["detail"], body
    return body


def test_one_error_shape_for_every_status(guarded):
    client, service = guarded
    assert _problem(client.get("/api/v1/nowhere"), 404)["type"] == "about:blank"
    not_allowed = client.delete("/api/v1/jobs")
    assert _problem(not_allowed, 405)["title"] == "Method Not Allowed"
    assert not_allowed.headers["allow"] == "GET, POST"
    assert _problem(client.get("/api/v1/jobs/nope"), 404)["type"] == "urn:paampc:problem:not-found"
    invalid = _problem(client.post("/api/v1/jobs", json={"system": "cartpole", "samples": 0}), 422)
    assert invalid["errors"] == [{"field": "samples", "reason": "Input should be greater than 0"}]
    assert _problem(client.get("/api/v1/jobs", params={"limit": 0}), 422)["errors"][0]["field"] == "query.limit"
    big = b'{"pad": "' + b"x" * (2 << 20) + b'"}'
    too_large = client.post("/api/v1/jobs", content=big, headers={"content-type": "application/json"})
    assert _problem(too_large, 413)["type"] == "urn:paampc:problem:too-large"
    anonymous = client.get("/api/v1/jobs", headers={"Authorization": ""})
    assert _problem(anonymous, 401)["title"] == "Unauthorized" and anonymous.headers["www-authenticate"] == "Bearer"
    study = client.post("/api/v1/studies", json={"system": "cartpole", "strategy": "sobol"}).json()["id"]
    _, robot = service.tokens.create("robot", "contract-robot", study)
    _problem(client.get("/api/v1/jobs", headers={"Authorization": f"Bearer {robot}"}), 403)
    client.post(f"/api/v1/studies/{study}/close")
    _problem(client.post(f"/api/v1/studies/{study}/ask", json={"client_id": "r"}), 409)
