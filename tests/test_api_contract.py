"""The shape of the REST contract: every list answers with one page envelope, and every study
operation has a typed response in the OpenAPI document (what a generated client is built from)."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from api.app import create_app
from services.service import ServiceSettings, SynthesisService

LISTS = ["/api/v1/campaigns", "/api/v1/jobs", "/api/v1/models", "/api/v1/studies", "/api/v1/trainings"]
NESTED_LISTS = ["/api/v1/jobs/{job_id}/shards", "/api/v1/studies/{study_id}/trials"]
"""Lists below one record (its id in the path)."""
ENVELOPE = {"items", "total", "limit", "offset"}


@pytest.fixture(scope="module")
def openapi() -> dict:
    return create_app().openapi()


def _success_schema(operation: dict) -> dict:
    # a create answers 201, or 200 for a repeat of its Idempotency-Key: the same type
    code = min(c for c in operation["responses"] if c.startswith("2"))
    return operation["responses"][code]["content"]["application/json"]["schema"]


def _component(openapi: dict, schema: dict) -> dict:
    return openapi["components"]["schemas"][schema["$ref"].rsplit("/", 1)[1]]


def test_every_paged_list_is_documented_as_the_one_envelope(openapi):
    paged = sorted(
        path
        for path, ops in openapi["paths"].items()
        if "get" in ops and {"limit", "offset"} <= {p["name"] for p in ops["get"].get("parameters", [])}
    )
    assert paged == sorted(LISTS + NESTED_LISTS)
    for path in paged:
        page = _component(openapi, _success_schema(openapi["paths"][path]["get"]))
        assert set(page["properties"]) == ENVELOPE and set(page["required"]) == ENVELOPE, path
        assert "$ref" in page["properties"]["items"]["items"], f"{path}: untyped items"


def test_every_study_operation_has_a_typed_response(openapi):
    studies = {path: ops for path, ops in openapi["paths"].items() if path.startswith("/api/v1/studies")}
    checked = set()
    for path, ops in studies.items():
        for method, operation in ops.items():
            if path.endswith(".csv"):
                continue  # text/csv for spreadsheets
            schema = _success_schema(operation)
            assert "$ref" in schema, f"{method.upper()} {path} answers an untyped body"
            assert _component(openapi, schema)["properties"], f"{method.upper()} {path}"
            checked.add(operation["operationId"])
    # the loop saw every study operation a robot or a person calls (the CSV export aside)
    assert {"createStudy", "listStudies", "getStudy", "addTrial", "listTrials", "closeStudy", "ask", "tell"} <= checked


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
    checked = set()
    for path, ops in openapi["paths"].items():
        for method, operation in ops.items():
            for status, response in operation["responses"].items():
                if status[0] in "45":
                    assert set(response["content"]) == {"application/problem+json"}, (method, path, status)
                    checked.add((operation["operationId"], status))
    assert {("createJob", "422"), ("getJob", "404"), ("tell", "409")} <= checked  # the loop saw the errors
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


def test_operation_ids_are_the_clients_method_names(openapi):
    ids = {op["operationId"] for ops in openapi["paths"].values() for op in ops.values()}
    assert {"createJob", "listJobs", "getJob", "cancelJob", "createStudy", "ask", "tell", "closeStudy"} <= ids
    assert all(i.isalnum() and i[0].islower() for i in ids), ids


def test_every_json_answer_is_typed(openapi):
    checked = set()
    for path, ops in openapi["paths"].items():
        for method, operation in ops.items():
            for status, response in operation["responses"].items():
                schema = response.get("content", {}).get("application/json", {}).get("schema")
                if schema is None or schema.get("format") == "binary" or path.endswith("/artifacts/{fmt}"):
                    continue  # CSV, problems, files (a model's model.json, its card, among them)
                typed = schema.get("$ref") or schema.get("items", {}).get("$ref")
                assert typed, f"{method.upper()} {path} {status} answers an untyped body"
                assert _component(openapi, {"$ref": typed})["properties"], (path, typed)
                checked.add(operation["operationId"])
    # the loop saw the JSON answers, not only the ones it skips
    assert {"createJob", "listJobs", "getJob", "getDataset", "getModel", "createStudy", "ask", "tell"} <= checked


def test_integer_inputs_are_bounded_within_64_bits(openapi):
    def integers(schema: dict, where: str):
        if "$ref" in schema:
            yield from integers(_component(openapi, schema), where)
        for sub in schema.get("anyOf", []) + schema.get("oneOf", []):
            yield from integers(sub, where)
        if schema.get("type") == "integer":
            yield where, schema
        for name, prop in schema.get("properties", {}).items():
            yield from integers(prop, f"{where}.{name}")
        if "items" in schema:
            yield from integers(schema["items"], f"{where}[]")

    found = []
    for path, ops in openapi["paths"].items():
        for operation in ops.values():
            for p in operation.get("parameters", []):
                found += integers(p["schema"], f"{path} {p['name']}")
            body = operation.get("requestBody", {}).get("content", {}).get("application/json", {}).get("schema")
            if body:
                found += integers(body, f"{path} body")
    assert found
    for where, schema in found:
        assert "minimum" in schema or "exclusiveMinimum" in schema, where
        assert schema.get("maximum", schema.get("exclusiveMaximum", 2**64)) <= 2**63 - 1, where


def test_a_tell_is_exactly_one_of_a_reward_or_a_crash(openapi):
    body = openapi["paths"]["/api/v1/studies/{study_id}/trials/{trial_id}/tell"]["post"]["requestBody"]
    variants = [_component(openapi, v) for v in body["content"]["application/json"]["schema"]["anyOf"]]
    assert [v["required"] for v in variants] == [["reward"], ["failed"]]
    assert all(v["additionalProperties"] is False for v in variants)
    assert "reward" not in variants[1]["properties"]


def test_with_auth_on_every_operation_but_health_declares_its_token_scope(guarded):
    client, _ = guarded
    doc = client.app.openapi()
    scheme = doc["components"]["securitySchemes"]["bearer"]
    assert (scheme["type"], scheme["scheme"]) == ("http", "bearer")
    scopes = {}
    for path, ops in doc["paths"].items():
        for operation in ops.values():
            robot = operation["operationId"] in ("ask", "tell")
            health = path.rsplit("/", 2)[-2:] in (["v1", "health"], ["health", "live"], ["health", "ready"])
            expected = None if health else [{"bearer": ["robot" if robot else "admin"]}]
            assert operation.get("security") == expected, path
            scopes[operation["operationId"]] = "open" if health else "robot" if robot else "admin"
    # the loop saw all three kinds: the open health checks, the robot's two operations, the admin's
    assert sorted(k for k, v in scopes.items() if v == "robot") == ["ask", "tell"]
    assert sum(v == "open" for v in scopes.values()) == 3 and "createJob" in scopes


def test_a_robot_token_works_behind_a_proxy_prefix(guarded):
    """The robot's study is the route's parameter, not a match on the URL: a root_path changes nothing."""
    client, service = guarded
    study = client.post("/api/v1/studies", json={"system": "cartpole", "strategy": "sobol"}).json()["id"]
    other = client.post("/api/v1/studies", json={"system": "cartpole", "strategy": "sobol"}).json()["id"]
    _, robot = service.tokens.create("robot", "proxied-robot", study)
    with TestClient(client.app, root_path="/behind/proxy", headers={"Authorization": f"Bearer {robot}"}) as proxied:
        trial = proxied.post(f"/behind/proxy/api/v1/studies/{study}/ask", json={"client_id": "r1"})
        assert trial.status_code == 200, trial.text
        told = proxied.post(
            f"/behind/proxy/api/v1/studies/{study}/trials/{trial.json()['trial_id']}/tell", json={"reward": 0.5}
        )
        assert told.status_code == 200 and told.json()["status"] == "completed"
        _problem(proxied.post(f"/behind/proxy/api/v1/studies/{other}/ask", json={"client_id": "r1"}), 403)
        _problem(proxied.get(f"/behind/proxy/api/v1/studies/{study}"), 403)
