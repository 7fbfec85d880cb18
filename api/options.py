"""Command-line options derived from a settings class (:class:`workers.settings.Settings`): one
``--name-with-dashes`` per field, its help the field's docstring, its choices the field's
literals, and its value checked by the class itself, so that a flag says and accepts exactly what
the REST field of the same name does.

An option left out keeps the field's default; a given value is parsed by pydantic (lax: "3" is
3, "true" is True; a list is comma-separated, a mapping KEY=VALUE,…) and refused with the flag's name and the reason."""

from __future__ import annotations

import argparse
import types
import typing
from collections.abc import Collection, Mapping
from typing import Any, Literal, TypeVar

from pydantic import ValidationError
from pydantic.fields import FieldInfo

from workers.errors import InvalidInputError
from workers.settings import Settings, plain

S = TypeVar("S", bound=Settings)


def flag(name: str) -> str:
    """The command-line option of field ``name``."""
    return "--" + name.replace("_", "-")


def _base(annotation: Any) -> Any:
    """The annotation without None and Annotated: int, float, bool, str, a Literal or a list."""
    if typing.get_origin(annotation) is typing.Annotated:
        return _base(typing.get_args(annotation)[0])
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        kinds = [a for a in typing.get_args(annotation) if a is not type(None)]
        return _base(kinds[0]) if len(kinds) == 1 else annotation
    return annotation


def _comma_list(text: str) -> list[str]:
    return [v.strip() for v in text.split(",")]


def _key_values(text: str) -> dict[str, str]:
    pairs = [v.strip().partition("=") for v in text.split(",")]
    if any(not key or not sep for key, sep, _ in pairs):
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE,… got {text!r}")
    return {key.strip(): value.strip() for key, _, value in pairs}


def _help(info: FieldInfo) -> str:
    text = plain(info.description or "")
    default = None if info.is_required() else info.get_default(call_default_factory=True)
    if default is not None and not isinstance(default, bool):
        text += f" (default {default})"
    return text.replace("%", "%%")  # argparse formats help with %


def add_settings_options(
    parser: argparse.ArgumentParser,
    settings: type[Settings],
    exclude: Collection[str] = (),
    aliases: Mapping[str, str] = {},
) -> None:
    """One option per field of ``settings`` but ``exclude``; ``aliases``: field → an older flag
    that is accepted too."""
    summary = plain(settings.__doc__ or "").split(":")[0].split(". ")[0].rstrip(".")
    group = parser.add_argument_group(f"{settings.__name__}: {summary}")
    for name, info in settings.model_fields.items():
        if name in exclude:
            continue
        flags = [flag(name), *([aliases[name]] if name in aliases else [])]
        kind = _base(info.annotation)
        kwargs: dict[str, Any] = {"dest": name, "default": None, "help": _help(info), "required": info.is_required()}
        if kind is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(kind) is Literal:
            kwargs["choices"] = [str(c) for c in typing.get_args(kind)]
        elif typing.get_origin(kind) is list:
            kwargs |= {"type": _comma_list, "metavar": "A,B,…"}
        elif typing.get_origin(kind) is dict:
            kwargs |= {"type": _key_values, "metavar": "KEY=N,…"}
        else:
            kwargs["metavar"] = getattr(kind, "__name__", "VALUE").upper()
        group.add_argument(*flags, **kwargs)


def settings_from_args(settings: type[S], args: argparse.Namespace, defaults: S | None = None) -> S:
    """The settings the options of :func:`add_settings_options` give over ``defaults`` (None: the
    class's), or :class:`InvalidInputError` naming the flag and why."""
    given = {name: getattr(args, name) for name in settings.model_fields if getattr(args, name, None) is not None}
    base = {} if defaults is None else defaults.model_dump()
    try:
        return settings.model_validate({**base, **given})
    except ValidationError as exc:
        first = exc.errors()[0]
        name = str(first["loc"][0]) if first["loc"] else ""
        where = flag(name) if name in given else name
        raise InvalidInputError(where, first["msg"]) from None
