"""The REST resources under /api/v1, one module each (jobs, datasets, trainings, models,
studies, meta), and what their routes share: the service they act on and the paging parameters
of their lists. The error statuses each operation documents come from api.errors.problems."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Header, Path, Query, Request

from api.schemas import ID_PATTERN, INT32_MAX, INT64_MAX
from services.service import SynthesisService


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


def link(operation_id: str, **parameters: str) -> dict[str, dict]:
    """An OpenAPI link from a response to ``operation_id`` with ``parameters`` (runtime
    expressions, e.g. ``$response.body#/id``): how a generated client or a fuzzer goes on."""
    return {operation_id: {"operationId": operation_id, "parameters": parameters}}


IdempotencyKey = Annotated[
    str | None,
    Header(max_length=200, description="a repeat with this key returns the first record (200)"),
]
