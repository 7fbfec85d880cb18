"""The base of every declared settings class (training, TuRBO, …): each setting is one field,
declared once with its type, default, range and a docstring.

The docstring is the field's description (pydantic's ``use_attribute_docstrings``), so what reads
a settings class — the REST request models (subclasses in :mod:`api.schemas`), the CLI options
(:mod:`api.options`) and their help — takes every name, default, range and word from here, and the
typed object itself travels from the route through the job store and Ray to the numerics."""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Annotated, Any, Self

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, create_model
from pydantic.fields import FieldInfo

from workers.errors import InvalidInputError

INT32_MAX = 2**31 - 1
"""Largest value of an SQL INTEGER column (PostgreSQL's is 32 bits): seeds, sizes, trial numbers."""


def _integral(value: object) -> object:
    # JSON Schema counts 3.0 as an integer; strict validation would refuse it
    return int(value) if isinstance(value, float) and value.is_integer() else value


JsonInt = Annotated[int, BeforeValidator(_integral)]
"""An integer of a request body: what JSON Schema calls one (7 or 7.0), never true or "7"."""


def Bounded(lower: int, upper: int) -> Any:
    """A :data:`JsonInt` in [lower, upper] that can also be a list item or an optional field
    (bounds given to Field there would not reach the JSON Schema through the validator)."""
    return Annotated[int, Field(ge=lower, le=upper), BeforeValidator(_integral)]


_ROLE = re.compile(r":[a-z]+:`~?([^`]+)`")


def plain(text: str) -> str:
    """A docstring as one line of plain text: reST roles and literals unwrapped (:attr:`System.x`
    → System.x, ``a`` → a), whitespace collapsed. What a REST description or a CLI help shows."""
    return " ".join(_ROLE.sub(r"\1", text).replace("``", "").split())


def plain_descriptions(schema: dict[str, Any]) -> None:
    """A settings class's JSON Schema with its descriptions in :func:`plain` text."""
    if "description" in schema:
        schema["description"] = plain(schema["description"])
    for prop in schema.get("properties", {}).values():
        if "description" in prop:
            prop["description"] = plain(prop["description"])


class Settings(BaseModel):
    """Settings of one computation: immutable, unknown names refused, each field's docstring its
    description. Python callers pass values as they are (a tuple for a list); a request model
    derived from the class is strict (see ``api.schemas.Strict``)."""

    model_config = ConfigDict(
        frozen=True, extra="forbid", use_attribute_docstrings=True, json_schema_extra=plain_descriptions
    )

    @classmethod
    def parse(cls, values: Mapping[str, Any]) -> Self:
        """The settings of ``values`` (field names), or :class:`InvalidInputError` naming the first
        refused field and why."""
        try:
            return cls.model_validate(dict(values))
        except ValidationError as exc:
            first = exc.errors()[0]
            raise InvalidInputError(".".join(str(p) for p in first["loc"]), first["msg"]) from None

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> Self:
        """The settings stored in a record that holds them among other fields (a stored request):
        the keys that are fields of this class; absent ones keep their defaults."""
        return cls.parse({k: v for k, v in record.items() if k in cls.model_fields})


class Overrides(Settings):
    """Optional overrides of some fields of another settings class (see :func:`overrides_of`)."""

    def given(self) -> dict[str, Any]:
        """The fields that override, by name."""
        return {k: v for k, v in self.model_dump().items() if v is not None}


def overrides_of(settings: type[Settings], names: tuple[str, ...], doc: str) -> type[Overrides]:
    """A settings class of optional overrides of the fields ``names`` of ``settings``: each of the
    same type, range and docstring, None (not overridden) by default; ``doc``: its docstring."""
    fields: dict[str, Any] = {}
    for name in names:
        info = settings.model_fields[name]
        fields[name] = (info.annotation | None, FieldInfo.merge_field_infos(info, default=None))
    return create_model(f"{settings.__name__}Overrides", __base__=Overrides, __doc__=doc, **fields)
