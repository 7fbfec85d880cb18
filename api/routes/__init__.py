"""The REST resources under /api/v1, one module each (jobs, datasets, trainings, models,
studies, meta), and what their routes share: the service they act on and the paging parameters
of their lists. The error statuses each operation documents come from api.errors.problems."""

from __future__ import annotations

import hashlib
from typing import Annotated

from fastapi import Depends, Header, Path, Query, Request, Response
from pydantic import BaseModel

from api.schemas import ID_PATTERN, INT64_MAX
from services.service import SynthesisService
from workers.settings import INT32_MAX


def get_service(request: Request) -> SynthesisService:
    return request.app.state.service


Service = Annotated[SynthesisService, Depends(get_service)]
Limit = Annotated[int, Query(ge=1, le=500, description="items per page")]
Offset = Annotated[int, Query(ge=0, le=INT64_MAX, description="items to skip, newest first")]
Id = Annotated[str, Path(pattern=ID_PATTERN, description="an id as the API gave it")]
Number = Annotated[int, Path(ge=0, le=INT32_MAX, description="a number within its parent, from 0")]


def repeated(model: type) -> dict[int, dict]:
    """The 200 of a create operation: a repeat with its Idempotency-Key answers the first record."""
    return {200: {"model": model, "description": "a repeat of an Idempotency-Key: the first record"}}


def not_modified() -> dict[int, dict]:
    """The 304 of a conditional read (see ``conditional``)."""
    return {304: {"description": "not modified: If-None-Match names the current ETag; no body"}}


def conditional(request: Request, body: BaseModel) -> Response:
    """``body`` as JSON with a strong ``ETag`` (a digest of those bytes) and ``Cache-Control:
    no-cache``, so that browsers revalidate; a bodiless 304 when the request's ``If-None-Match``
    names that tag (or is ``*``). A poller that sends back the tag gets 304 until something changed."""
    content = body.model_dump_json(by_alias=True).encode()
    tag = f'"{hashlib.blake2b(content, digest_size=16).hexdigest()}"'
    headers = {"ETag": tag, "Cache-Control": "no-cache"}
    wanted = {t.strip().removeprefix("W/") for t in request.headers.get("if-none-match", "").split(",")}
    if tag in wanted or "*" in wanted:
        return Response(status_code=304, headers=headers)
    return Response(content, media_type="application/json", headers=headers)


def link(operation_id: str, **parameters: str) -> dict[str, dict]:
    """An OpenAPI link from a response to ``operation_id`` with ``parameters`` (runtime
    expressions, e.g. ``$response.body#/id``): how a generated client or a fuzzer goes on."""
    return {operation_id: {"operationId": operation_id, "parameters": parameters}}


IdempotencyKey = Annotated[
    str | None,
    Header(max_length=200, description="a repeat with this key returns the first record (200)"),
]
