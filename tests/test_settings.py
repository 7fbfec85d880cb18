"""Every setting is declared once: each field of a settings class reaches the REST request model
and the CLI derived from it, with its docstring, default and range, and nothing else declares it."""

from __future__ import annotations

import argparse

import pytest
from pydantic import Field

from api.cli import build_parser
from api.options import add_settings_options, flag, settings_from_args
from api.schemas import JobCreate, SolverOptions, StudyCreate, StudySettings, TrainingCreate
from workers.errors import InvalidInputError
from workers.job import Sampling
from workers.settings import JsonInt, Settings, plain
from workers.systems import SolverOverrides
from workers.training import TrainingSettings
from workers.turbo import TurboOptions, TurboSettings

# (settings class, the REST request model derived from it, the CLI command derived from it)
DECLARED = [
    (TrainingSettings, TrainingCreate, "train"),
    (Sampling, JobCreate, "synth"),
    (SolverOverrides, SolverOptions, "synth"),
    (TurboOptions, StudyCreate, None),
]
SYSTEM_DEFAULTED = {"length_init", "failure_tolerance"}
"""StudyCreate's two TuRBO fields whose REST default is the system's (StudyDefaults), not TurboOptions'."""


def _subcommand(name: str) -> argparse.ArgumentParser:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


@pytest.mark.parametrize(("settings", "request_model", "command"), DECLARED, ids=lambda v: getattr(v, "__name__", v))
def test_every_declared_field_is_in_the_rest_schema_and_the_cli(settings, request_model, command):
    schema = request_model.model_json_schema()["properties"]
    options = {} if command is None else {a.dest: a for a in _subcommand(command)._actions}
    checked = 0
    for name, info in settings.model_fields.items():
        assert info.description, f"{settings.__name__}.{name} has no docstring"
        prop = schema[name]  # a field missing from the REST model fails here
        if name not in SYSTEM_DEFAULTED:
            assert prop["description"] == plain(info.description)
            assert prop.get("default") == (None if info.is_required() else info.get_default())
        if command is not None:
            action = options[name]  # ... and from the CLI here
            assert flag(name) in action.option_strings
            assert plain(info.description)[:40] in action.help
        checked += 1
    assert checked == len(settings.model_fields) >= 4


def test_the_ranges_of_a_declaration_are_the_rest_models():
    """A declared range refuses the same values at the REST edge and on the command line."""
    body = {"dataset_id": "d", "sensitivity_smoothness": -1.0}
    with pytest.raises(ValueError, match="greater than or equal to 0"):
        TrainingCreate.model_validate(body)
    args = _subcommand("train").parse_args(["--dataset", "d", "--out", "m", "--sensitivity-smoothness", "-1"])
    with pytest.raises(InvalidInputError) as err:
        settings_from_args(TrainingSettings, args)
    assert err.value.field == "--sensitivity-smoothness"
    assert "greater than or equal to 0" in err.value.reason


def test_a_new_option_needs_only_its_declaration():
    """What a later option gets by being declared: a flag with its help and range, and a field of
    any request model derived from its class."""

    class Knobs(Settings):
        gain: float = Field(1.5, gt=0)
        """How hard to push [N/rad]."""
        rounds: JsonInt = Field(3, ge=1)
        """How many times."""

    class KnobsCreate(Knobs):
        name: str

    parser = argparse.ArgumentParser()
    add_settings_options(parser, Knobs)
    assert "How hard to push [N/rad]. (default 1.5)" in parser.format_help()
    assert settings_from_args(Knobs, parser.parse_args(["--rounds", "7"])) == Knobs(rounds=7)
    with pytest.raises(InvalidInputError, match="--gain: Input should be greater than 0"):
        settings_from_args(Knobs, parser.parse_args(["--gain", "-2"]))
    schema = KnobsCreate.model_json_schema()["properties"]
    assert schema["gain"] == {
        "default": 1.5,
        "description": "How hard to push [N/rad].",
        "exclusiveMinimum": 0,
        "title": "Gain",
        "type": "number",
    }


def test_the_typed_settings_travel_from_the_request():
    body = TrainingCreate.model_validate({"dataset_id": "d", "epochs": 7, "follow": True})
    settings = body.settings()
    assert type(settings) is TrainingSettings and settings.epochs == 7
    assert TrainingSettings.from_record(body.model_dump()) == settings  # as the training runner reads a row
    spec = StudyCreate.model_validate({"system": "cartpole", "n_init": 2}).store_spec()
    stored = TurboSettings.model_validate({**spec["settings"], "plateau_reward": spec["failure_reward"]})
    assert stored.n_init == 2 and stored.length_init == 0.4  # the cartpole's own L_init
    # what a study answers with is the settings class itself
    assert set(StudySettings.model_fields) == set(TurboSettings.model_fields)
