"""The model card: the shipped version-1 model loads unchanged and evaluates as before, a
version-2 card round-trips, and every way a model can be unusable is a typed error."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from workers.errors import InvalidInputError, PaampcError
from workers.export_c import export_c
from workers.model_card import CARD_VERSION, ModelError, Provenance, card_from_json, load_model_card
from workers.policy import AmpcPolicy
from workers.structures import AmpcStructure

SHIPPED = Path(__file__).resolve().parents[1] / "models" / "cartpole"

# π, Ũ and G̃ of the shipped model at four states, computed with the dict-based evaluator that
# preceded the model card (commit 091ef9f), before it was replaced
REFERENCE = [
    (
        [0.0, np.pi, 0.0, 0.0],
        None,
        -7.858334622798977,
        -7.858334622798977,
        [-5.875839933926509, 0.03327112661926629, 0.0026338949082780967, 0.041154552628121455, 2.7248931067361872],
    ),
    (
        [0.05, 3.0, 0.1, -0.5],
        {"M": 0.8},
        -9.0,
        -9.155665413933914,
        [-5.2126349762440025, 0.05565600242706923, 0.007915001533105558, 0.0650324654331831, 3.1837494183622983],
    ),
    (
        [-0.2, 0.3, 0.8, 2.0],
        {"m_add": 0.01, "C1": -7.0},
        7.314595352555179,
        7.903180061194648,
        [-85.12638247857221, -13.140538267754653, 0.2848868312046273, 13.832454534484436, -333.80724247841096],
    ),
    (
        [0.1, -1.2, -0.4, 5.0],
        None,
        -9.0,
        -9.321386249323009,
        [12.348974245894107, 0.02114150172883699, -0.014496618005634704, -0.030740158151271513, 12.117023052988188],
    ),
]


@pytest.fixture(scope="module")
def shipped():
    return load_model_card(SHIPPED, "cartpole")


def _write(tmp_path: Path, doc) -> Path:
    path = tmp_path / "model.json"
    path.write_text(json.dumps(doc))
    return path


def test_shipped_version_1_model_loads_with_its_fields(shipped):
    assert json.loads((SHIPPED / "model.json").read_text())["format_version"] == 1
    assert shipped.system == "cartpole" and shipped.parameter_names == ("m_add", "M", "C1", "C2", "C3")
    assert shipped.structure == AmpcStructure() and shipped.structure.kind == "ampc"
    assert shipped.input_features == ("x", "sin(theta)", "cos(theta)", "v", "omega")
    assert shipped.state_units is None and shipped.parameter_units[1] == "kg"
    assert shipped.action_net.hidden == (64,) * 4 and shipped.sensitivity_net.hidden == (64,) * 6
    assert shipped.control_dt == 0.1 and shipped.u_max.tolist() == [9.0]
    assert isinstance(shipped.provenance, Provenance) and shipped.provenance.git_commit
    assert len(shipped.provenance.datasets) == 2 and shipped.provenance.ok_rows == 12068
    assert shipped.validation["nominal_hanging"]["success_rate"] == 1.0 and len(shipped.history) == 721


@pytest.mark.parametrize(("state", "theta", "u", "u_nominal", "g"), REFERENCE)
def test_shipped_model_evaluates_as_before_the_card(shipped, state, theta, u, u_nominal, g):
    # equal up to rounding: the BLAS kernel numpy picks depends on the CPU, so last bits may differ
    policy = AmpcPolicy(shipped)
    assert policy(state, theta).tolist() == pytest.approx([u], rel=1e-12, abs=1e-12)
    assert policy.nominal_action(np.array(state)).tolist() == pytest.approx([u_nominal], rel=1e-12, abs=1e-12)
    assert policy.sensitivity(np.array(state)).ravel().tolist() == pytest.approx(g, rel=1e-12, abs=1e-12)


def test_shipped_c_source_is_what_the_card_exports(shipped):
    header, source = export_c(shipped)
    assert header == (SHIPPED / "paampc_policy.h").read_text()
    assert source == (SHIPPED / "paampc_policy.c").read_text()


def test_version_2_round_trip(shipped, tmp_path):
    doc = shipped.to_json()
    assert doc["format_version"] == CARD_VERSION == 2 and doc["structure"] == {"kind": "ampc"}
    assert doc["input_features"] == list(shipped.input_features)
    again = load_model_card(_write(tmp_path, doc))
    assert again.to_json() == doc
    np.testing.assert_array_equal(again.action_net.weights[2], shipped.action_net.weights[2])
    state = np.array([0.05, 3.0, 0.1, -0.5])
    assert AmpcPolicy(again)(state, {"C1": -7.5}).tolist() == AmpcPolicy(shipped)(state, {"C1": -7.5}).tolist()


def test_version_1_provenance_of_the_training_service_is_read_as_the_same_keys(shipped):
    doc = json.loads((SHIPPED / "model.json").read_text())
    doc["provenance"] = {"dataset_dir": "/d", "dataset_rows": 5, "ok_rows": 4, "seed": 1, "code_version": "0.1.0"}
    card = card_from_json(doc)
    assert card.provenance == Provenance(("/d",), 5, 4, 1, "0.1.0", None)
    assert set(card.to_json()["provenance"]) == set(shipped.to_json()["provenance"])


def _broken(shipped, **changes) -> dict:
    doc = shipped.to_json()
    for key, value in changes.items():
        if value is None:
            del doc[key]
        else:
            doc[key] = value
    return doc


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"format_version": 7}, "format version 7; readable: 1, 2"),
        ({"format_version": None}, "format version None"),
        ({"system": None}, "lacks the field 'system'"),
        ({"structure": {"kind": "robot"}}, "structure.kind: unknown 'robot'"),
        ({"theta_nominal": [0.0, 1.0]}, "theta_nominal: needs 5 values"),
        ({"angle_states": [7]}, "angle_states: must be distinct state indices"),
        ({"input_features": ["x", "theta", "v", "omega"]}, "input_features"),
        ({"normalisation": {"input_mean": [0.0]}}, "lacks the field 'input_scale'"),
    ],
)
def test_inconsistent_cards_are_model_errors_with_the_field(shipped, tmp_path, changes, message):
    with pytest.raises(ModelError, match=message) as err:
        load_model_card(_write(tmp_path, _broken(shipped, **changes)))
    assert err.value.field == "model" and err.value.path == str(tmp_path / "model.json")


def test_bad_networks_name_the_network(shipped):
    doc = shipped.to_json()
    doc["action_net"]["activation"] = "sigmoid"
    with pytest.raises(ModelError, match=r"action_net\.activation: unknown 'sigmoid'"):
        card_from_json(doc)
    doc = shipped.to_json()
    doc["sensitivity_net"]["weights"][1] = doc["sensitivity_net"]["weights"][1][:3]
    with pytest.raises(ModelError, match=r"sensitivity_net\.weights\[1\]: weight \(3, 64\)"):
        card_from_json(doc)


def test_unreadable_models_are_model_errors_never_os_or_json_errors(tmp_path):
    for path in (tmp_path / "nowhere", tmp_path / "missing.json", tmp_path):  # tmp_path: no model.json in it
        with pytest.raises(ModelError, match="cannot read a model at"):
            load_model_card(path)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ModelError, match="not JSON"):
        load_model_card(tmp_path / "bad.json")
    with pytest.raises(ModelError, match="not a JSON object"):
        load_model_card(_write(tmp_path, [1, 2]))


def test_a_model_of_another_system_is_refused_with_the_naming_field(tmp_path):
    with pytest.raises(ModelError, match="is a cartpole model, not wheelbot") as err:
        load_model_card(SHIPPED, "wheelbot", field="policy_model")
    assert err.value.field == "policy_model"
    # every model error is an input error of paampc's one root (HTTP 422, CLI exit 2)
    assert isinstance(err.value, InvalidInputError) and isinstance(err.value, PaampcError)


def test_policy_inputs_are_checked_with_the_field(shipped):
    policy = AmpcPolicy(shipped)
    with pytest.raises(InvalidInputError, match="unknown parameters") as err:
        policy([0.0, 3.0, 0.0, 0.0], {"mass": 1.0})
    assert err.value.field == "theta.mass"
    with pytest.raises(InvalidInputError, match="needs 5 values") as err:
        policy([0.0, 3.0, 0.0, 0.0], np.zeros(3))
    assert err.value.field == "theta"
