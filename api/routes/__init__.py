"""The REST resources under /api/v1, one module each (jobs, datasets, trainings, models,
studies, meta), and what their routes share: the service they act on and the paging parameters
of their lists. The error statuses each operation documents come from api.errors.problems."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Header, Query, Request

from services.service import SynthesisService


def get_service(request: Request) -> SynthesisService:
    return request.app.state.service


Service = Annotated[SynthesisService, Depends(get_service)]
Limit = Annotated[int, Query(ge=1, le=500, description="items per page")]
Offset = Annotated[int, Query(ge=0, description="items to skip, newest first")]
IdempotencyKey = Annotated[
    str | None,
    Header(max_length=200, description="a repeat with this key returns the first record (200)"),
]
