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
