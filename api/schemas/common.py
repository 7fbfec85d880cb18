"""What every part of the REST contract shares: ids and limits, the strict request base, the
registered systems, responses filled from rows, the page envelope, the problem body."""

from __future__ import annotations

import re
from datetime import datetime
from typing import Annotated, Any, Generic, Literal, Self, TypeVar

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
)

from services.job_store import as_utc
from workers.systems import system_names

INT64_MAX = 2**63 - 1
"""Largest OFFSET SQLite and PostgreSQL take."""
MAX_SHARDS = 10_000
"""Shards one job may have: each is a row written when the job is queued."""
ID_PATTERN = r"^[A-Za-z0-9_.-]{1,64}$"
"""What every id of this API looks like (hex for created records, a directory name for a shipped model)."""


class Strict(BaseModel):
    """A request body: unknown fields and coerced types (false for 0, "1" for 1) are refused, so
    that what the schema says is what is accepted."""

    model_config = ConfigDict(extra="forbid", strict=True)


_CONTROL_IN_LABEL = "\\x00-\\x1f\\x7f-\\x9f"
_CONTROL_IN_TEXT = "\\x00-\\x08\\x0b\\x0c\\x0e-\\x1f\\x7f-\\x9f"


def _without_control(forbidden: str, allowed: str) -> AfterValidator:
    # PostgreSQL cannot store NUL in text (a 500 where SQLite took it), and the other control
    # characters are invisible in a log, a table or a CSV cell: refused where the input enters
    found = re.compile(f"[{forbidden}]")

    def check(value: str) -> str:
        if (hit := found.search(value)) is not None:
            raise ValueError(f"control character U+{ord(hit.group()):04X} at {hit.start()}; {allowed}")
        return value

    return AfterValidator(check)


Label = Annotated[
    str,
    _without_control(_CONTROL_IN_LABEL, "ids and names take no control characters (U+0000-U+001F, U+007F-U+009F)"),
    Field(json_schema_extra={"pattern": f"^[^{_CONTROL_IN_LABEL}]*$"}),
]
"""A name or id a client chooses (client_id, a robot, a request id): printable, on one line."""
Text = Annotated[
    str,
    _without_control(_CONTROL_IN_TEXT, "text takes no control characters but tab, line feed and carriage return"),
    Field(json_schema_extra={"pattern": f"^[^{_CONTROL_IN_TEXT}]*$"}),
]
"""Free text for people (a failure reason): a Label that may also hold tabs and line breaks."""


def registered_system(name: str) -> str:
    """``name`` if a system of that name is registered, else a validation error listing them."""
    if name not in system_names():
        raise ValueError(f"unknown system {name!r}; known systems: {', '.join(system_names())}")
    return name


def _system_enum(schema: dict[str, Any]) -> None:
    # the registered systems, read when the schema is built: a plugin installed later appears
    # in the document of the next start, and a client can offer the names as a choice
    schema["enum"] = system_names()


SystemName = Annotated[
    str, Field(description="a registered system (GET /systems)", examples=["cartpole"], json_schema_extra=_system_enum)
]
Strategy = Literal["turbo", "sobol", "optuna-tpe", "optuna-gp"]
"""How a study suggests θ: paampc's TuRBO, a scrambled Sobol sequence, or Optuna's TPE or GP
sampler (workers.optuna_samplers) under the same robot semantics."""


UtcDatetime = Annotated[datetime, AfterValidator(as_utc)]
"""A timestamp of a row, in UTC (SQLite hands them back naive)."""


class FromRow(BaseModel):
    """A response filled from the attributes of a record (an ORM row, a row of a select, a
    dataclass) of the same names; :meth:`of` adds the fields the record does not hold."""

    model_config = ConfigDict(from_attributes=True)

    @classmethod
    def of(cls, record: object, **computed: object) -> Self:
        """The response of ``record``, with ``computed`` (field → value) over its attributes."""
        return cls.model_validate(_Overlay(record, computed) if computed else record)


class _Overlay:
    """``record``'s attributes with ``computed`` over them, as from_attributes reads them."""

    def __init__(self, record: object, computed: dict[str, object]) -> None:
        self._record, self._computed = record, computed

    def __getattr__(self, name: str) -> object:
        return self._computed[name] if name in self._computed else getattr(self._record, name)


Item = TypeVar("Item", bound=BaseModel)


class Page(BaseModel, Generic[Item]):
    """One page of a list, newest first: every list endpoint answers with this envelope."""

    items: list[Item]
    total: int = Field(description="items in the whole list")
    limit: int
    offset: int


class SystemOut(BaseModel):
    """A registered system: its states, inputs and MPC parameters θ."""

    system: str
    state_names: list[str]
    state_units: list[str]
    input_names: list[str]
    input_units: list[str]
    parameter_names: list[str]
    parameter_units: list[str]
    theta_nominal: list[float] = Field(description="θ_nom, one value per parameter")
    theta_bound: list[float] = Field(description="the tuning range θ_nom ± bound, one value per parameter")
    u_min: list[float]
    u_max: list[float]


class HealthOut(BaseModel):
    """The service answers."""

    status: Literal["ok"]
    version: str = Field(description="the code version")


class FieldError(BaseModel):
    """One invalid input: where it is and why it was refused."""

    field: str = Field(
        description="dotted name of the input (body fields bare, others prefixed: 'query.limit', 'path.job_id'); "
        "empty where the body as a whole was refused",
        examples=["samples"],
    )
    reason: str = Field(description="why, in words a user can act on", examples=["Input should be greater than 0"])


class Problem(BaseModel):
    """Every error body (RFC 9457 problem details, media type application/problem+json)."""

    type: str = Field(
        description="URI naming the kind of problem: urn:paampc:problem:<kind>, or about:blank for a plain HTTP "
        "status (an unknown path, a method a path does not allow)",
        examples=["urn:paampc:problem:invalid-input"],
    )
    title: str = Field(description="short summary of the kind, the same for every problem of a type")
    status: int = Field(ge=400, le=599, description="the HTTP status code")
    detail: str = Field(description="what went wrong with this request")
    errors: list[FieldError] = Field(
        default_factory=list, description="invalid input (422): one entry per refused field; empty otherwise"
    )
