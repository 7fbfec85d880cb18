"""Training on a small real dataset, and the numpy and C evaluators against PyTorch."""

from __future__ import annotations

import ctypes
import json
import subprocess
from dataclasses import replace

import numpy as np
import pyarrow.compute as pc
import pytest

from services.dataset_store import Dataset
from services.training_data import load_training_data
from workers.errors import DatasetError, InvalidInputError
from workers.export_c import export_c
from workers.job import JobSpec
from workers.model_card import layer_activations, load_model_card
from workers.policy import AmpcPolicy
from workers.shard import run_shard
from workers.training import TrainingSettings, train
from workers.training.networks import torch_policy


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    """A real 80-sample cartpole dataset in two committed shards."""
    root = tmp_path_factory.mktemp("train") / "ds"
    ds = Dataset(root)
    spec = JobSpec("cartpole", 80, shard_size=40, seed=21, check_fraction=0.0)
    ds.create_or_verify("train", spec)
    for i in range(spec.n_shards):
        table, summary = run_shard(spec.shard("train", i))
        ds.commit_shard(i, table, summary.to_json())
    return root


SMALL_NETS = TrainingSettings(
    action_hidden=[32, 32],
    sensitivity_hidden=[32, 32, 32],
    # a linear skip, so that every evaluator below is checked with one (the shipped models have none)
    linear_skip=True,
    # the paper's mix, so that every evaluator below is checked on ReLU and tanh layers
    activation="relu-tanh",
    action_lr=3e-3,
    sensitivity_lr=3e-3,
    epochs=300,
    patience=300,
    batch_size=64,
    seed=3,
)


@pytest.fixture(scope="module")
def model(dataset_dir):
    return train(load_training_data(dataset_dir), SMALL_NETS)


def test_loader_streams_the_first_steps_of_committed_ok_rows_of_either_layout(dataset_dir, tmp_path):
    """The flat columns (layout 2) and the first step of the trajectories (layout 1, written before
    them) give the same arrays, those of the ok rows in shard order; orphans are not read."""
    import json

    import pyarrow.parquet as pq

    data = load_training_data(dataset_dir)
    table = Dataset(dataset_dir).read_table()
    ok = table.filter(pc.equal(table.column("status"), "ok"))
    np.testing.assert_array_equal(data.states, ok.column("x0").combine_chunks().to_numpy_ndarray())
    np.testing.assert_array_equal(data.u0, ok.column("u_opt").combine_chunks().to_numpy_ndarray()[:, 0])
    np.testing.assert_array_equal(data.g0, ok.column("du_dtheta").combine_chunks().to_numpy_ndarray()[:, 0])
    assert data.n_rows_total == table.num_rows and data.n_shards == 2

    old = Dataset(tmp_path / "v1")
    old.create_or_verify("train", JobSpec.from_json(Dataset(dataset_dir).spec()))
    for i, entry in Dataset(dataset_dir).manifest().items():
        shard = pq.read_table(Dataset(dataset_dir).shard_path(entry))
        meta = {**json.loads(shard.schema.metadata[b"paampc"]), "schema_version": 1}
        v1 = shard.drop_columns(["u0", "du0_dtheta", "du0_dx0", "fd_x0_max_rel_error"])
        old.commit_shard(i, v1.replace_schema_metadata({"paampc": json.dumps(meta)}), entry.summary)
    pq.write_table(table, old.shard_dir / "shard-000002.crashed.parquet")  # an orphan: never read
    legacy = load_training_data(old.root)
    for name in ("states", "u0", "g0"):
        np.testing.assert_array_equal(getattr(legacy, name), getattr(data, name))
    assert legacy.n_rows_total == table.num_rows


def test_training_reads_only_ok_rows_and_converges(dataset_dir, model):
    data = load_training_data(dataset_dir)
    table = Dataset(dataset_dir).read_table()
    assert len(data.states) == table.column("status").to_pylist().count("ok")
    # The bound: on the samples it fitted, the action network must beat the best constant
    # predictor (the mean, whose l1.5 loss on the normalised targets is the first value below)
    # by a factor of 3; a network that learned nothing stays near 1.
    u = data.u0[:, 0] / 9.0
    e = np.abs(u - u.mean())
    constant = (e**1.5).mean() + 0.1 * e.mean()
    train_losses = [h["train_loss"] for h in model.card.history if h["network"] == "action"]
    assert train_losses[-1] < constant / 3
    assert train_losses[-1] < train_losses[0]
    assert set(model.card.metrics) >= {"rmse_u", "rmse_u_rel", "rmse_g", "rmse_g_rel"}


def test_training_is_deterministic(dataset_dir, model):
    again = train(load_training_data(dataset_dir), SMALL_NETS)
    assert again.card.action_net.to_json() == model.card.action_net.to_json()


def _random_inputs(card, n=200, seed=0):
    rng = np.random.default_rng(seed)
    states = rng.uniform([-0.4, -4, -2, -12], [0.4, 4, 2, 12], size=(n, 4))
    nom, bound = card.theta_nominal, card.theta_bound
    thetas = rng.uniform(nom - bound, nom + bound, size=(n, 5))
    return states, thetas


def test_numpy_policy_matches_torch(model):
    import torch

    states, thetas = _random_inputs(model.card)
    ref = torch_policy(model.card)(torch.from_numpy(states), torch.from_numpy(thetas)).detach().numpy()
    pol = AmpcPolicy(model.card)
    got = np.array([pol(s, t) for s, t in zip(states, thetas, strict=True)])
    np.testing.assert_allclose(got, ref, atol=1e-10)


def test_c_export_compiles_and_matches_torch(model, tmp_path):
    import torch

    header, source = export_c(model.card)
    (tmp_path / "paampc_policy.h").write_text(header)
    (tmp_path / "paampc_policy.c").write_text(source)
    lib = tmp_path / "libpolicy.so"
    subprocess.run(
        [
            "gcc",
            "-std=c99",
            "-O2",
            "-Wall",
            "-Werror",
            "-pedantic",
            "-shared",
            "-fPIC",
            str(tmp_path / "paampc_policy.c"),
            "-o",
            str(lib),
            "-lm",
        ],
        check=True,
    )
    c = ctypes.CDLL(str(lib))
    dbl = ctypes.POINTER(ctypes.c_double)
    c.paampc_policy.argtypes = [dbl, dbl, dbl]
    states, thetas = _random_inputs(model.card, seed=1)
    ref = torch_policy(model.card)(torch.from_numpy(states), torch.from_numpy(thetas)).detach().numpy()
    out = np.zeros(1)
    for s, t, r in zip(states, thetas, ref, strict=True):
        s, t = np.ascontiguousarray(s), np.ascontiguousarray(t)
        c.paampc_policy(s.ctypes.data_as(dbl), t.ctypes.data_as(dbl), out.ctypes.data_as(dbl))
        assert abs(out[0] - r[0]) <= 1e-5


def test_relu_tanh_puts_relu_first_and_tanh_last():
    assert layer_activations("relu-tanh", 4) == ["relu", "relu", "tanh", "tanh"]
    assert layer_activations("relu-tanh", 3) == ["relu", "tanh", "tanh"]
    assert layer_activations("gelu", 2) == ["gelu", "gelu"]
    with pytest.raises(InvalidInputError, match="unknown activation") as err:
        layer_activations("sigmoid", 2)
    assert err.value.field == "activation"


def test_a_training_view_trains_as_its_dataset_does_in_float32_and_is_read_only(dataset_dir, tmp_path):
    """The committed view holds the ok rows' training columns in float32, in shard order, with the
    source's job spec; loading it gives the dataset's arrays to float32 precision, and it refuses
    to be written twice or synthesised into."""
    from services.dataset_store import write_training_view

    data = load_training_data(dataset_dir)
    entry = write_training_view(dataset_dir, tmp_path / "view")
    view = load_training_data(tmp_path / "view")
    assert entry.n_rows == len(data.states) == len(view.states) <= data.n_rows_total
    for name in ("states", "u0", "g0", "dx0"):
        ours, theirs = getattr(view, name), getattr(data, name)
        np.testing.assert_array_equal(ours, theirs.astype(np.float32).astype(float))
        assert ours.dtype == np.float64
    stored = json.loads((tmp_path / "view" / "view.json").read_text())
    assert stored["job"] == Dataset(dataset_dir).spec() and stored["ok_rows"] == entry.n_rows
    with pytest.raises(DatasetError, match="written once"):
        write_training_view(dataset_dir, tmp_path / "view")
    with pytest.raises(DatasetError, match="training view"):
        Dataset(tmp_path / "view").create_or_verify("again", JobSpec("cartpole", 80, shard_size=40))


def test_bad_training_inputs(tmp_path):
    empty = Dataset(tmp_path / "empty")
    empty.create_or_verify("empty", JobSpec("cartpole", 1))
    with pytest.raises(DatasetError, match="no finished shard"):
        load_training_data(tmp_path / "empty")
    with pytest.raises(InvalidInputError) as err:
        TrainingSettings.parse({"action_hidden": [32], "activation": "sigmoid"})
    assert err.value.field == "activation"
    with pytest.raises(InvalidInputError) as err:
        TrainingSettings.parse({"action_hidden": [32, 0]})
    assert err.value.field == "action_hidden.1"
    with pytest.raises(InvalidInputError) as err:
        TrainingSettings.parse({"val_fraction": 0.9})
    assert err.value.field == "val_fraction"


def test_validation_and_artifacts_round_trip(model, tmp_path):
    from api.client import load_policy
    from services.model_store import save_model
    from workers.training import ValidationSettings, validate_closed_loop

    report = validate_closed_loop(model.card, ValidationSettings(instances=2, random_states=1, duration_s=2.0))
    for key in ("nominal_hanging", "nominal_random_states", "instances_theta_nominal", "instances_theta_true"):
        assert 0.0 <= report[key]["success_rate"] <= 1.0 and report[key]["episodes"] >= 1
    save_model(replace(model.card, validation=report), model.torch_state, tmp_path / "m")
    assert {p.name for p in (tmp_path / "m").iterdir()} == {
        "model.json",
        "weights.pt",
        "model.onnx",
        "paampc_policy.c",
        "paampc_policy.h",
    }
    policy = load_policy(tmp_path / "m")
    state = np.array([0.0, 3.0, 0.0, 0.0])
    np.testing.assert_allclose(policy(state, {"M": 0.8}), AmpcPolicy(model.card)(state, {"M": 0.8}))
    with pytest.raises(InvalidInputError, match="unknown parameters") as err:
        policy(state, {"mass": 1.0})
    assert err.value.field == "theta.mass"
    assert load_model_card(tmp_path / "m").validation == report


def test_one_pipeline_trains_validates_and_saves_with_provenance(dataset_dir, tmp_path):
    """train → validate → save as both `paampc train` and the training service run it."""
    from services.model_store import train_validate_save

    data = load_training_data(dataset_dir)
    settings = TrainingSettings(
        action_hidden=[8],
        sensitivity_hidden=[8],
        epochs=3,
        patience=3,
        seed=5,
        validation_instances=1,
        validation_states=0,
    )
    card, path = train_validate_save(data, settings, tmp_path)
    saved = load_model_card(path, "cartpole")
    assert saved.to_json() == card.to_json()
    assert saved.provenance.datasets == (str(dataset_dir),) and saved.provenance.seed == 5
    assert (saved.provenance.ok_rows, saved.provenance.dataset_rows) == (len(data.states), data.n_rows_total)
    assert saved.validation["instances_theta_true"]["episodes"] == 1
    assert saved.settings["action_hidden"] == [8] and saved.settings["epochs"] == 3
    assert saved.settings["activation"] == "tanh"  # the cartpole's own, filled in where the settings left it


def test_onnx_export_matches_torch(model, tmp_path):
    import onnxruntime as ort
    import torch

    from services.model_store import export_onnx

    export_onnx(model.card, tmp_path / "m.onnx")
    states, thetas = _random_inputs(model.card, seed=2)
    ref = torch_policy(model.card)(torch.from_numpy(states), torch.from_numpy(thetas)).detach().numpy()
    got = ort.InferenceSession(str(tmp_path / "m.onnx")).run(None, {"state": states, "theta": thetas})[0]
    np.testing.assert_allclose(got, ref, atol=1e-10)


def test_mirror_images_carry_exact_labels_and_stay_out_of_the_hold_out():
    from workers.systems import get_system
    from workers.training import MirroredSamples, TrainingData

    wheelbot = get_system("wheelbot")
    region = wheelbot.default_region
    rng = np.random.default_rng(0)
    states = np.array([region.sample(rng) for _ in range(60)])
    # the balancing LQR respects the symmetries and ignores q_R: a label we can recompute
    u0 = np.array([wheelbot.lqr_input(x) for x in states])
    g0 = rng.normal(size=(60, 2, 11))
    images = MirroredSamples(states, u0, g0, wheelbot, rng, (region.lower, region.upper))
    xs, us, gs = images.rows(np.arange(len(images)))
    assert xs.shape == (240, 10) and us.shape == (240, 2) and gs.shape == (240, 2, 11)
    np.testing.assert_allclose(us, [wheelbot.lqr_input(x) for x in xs], atol=1e-12)
    sx, su = (np.asarray(v, dtype=float) for v in wheelbot.symmetries[0])
    np.testing.assert_array_equal(xs[60:120, :7], states[:, :7] * sx[:7])
    np.testing.assert_array_equal(gs[60:120], g0 * su[None, :, None])
    q_r = xs[60:, 7]
    assert np.all((q_r >= region.lower[7]) & (q_r <= region.upper[7])) and not np.allclose(
        q_r, -np.tile(states[:, 7], 3)
    )

    # ∂u/∂x of the (clipped) LQR by central differences: the Sobolev label, mirrored as S_u J S
    def lqr_jacobian(x: np.ndarray) -> np.ndarray:
        eye = 1e-7 * np.eye(10)
        return np.stack([(wheelbot.lqr_input(x + e) - wheelbot.lqr_input(x - e)) / 2e-7 for e in eye], axis=1)

    dx0 = np.array([lqr_jacobian(x) for x in states])
    with_jac = MirroredSamples(states, u0, g0, wheelbot, rng, (region.lower, region.upper), dx0=dx0)
    np.testing.assert_allclose(with_jac.jacobians(np.arange(240)), [lqr_jacobian(x) for x in xs], atol=1e-6)

    data = TrainingData(states, u0, g0, {"system": "wheelbot", "dt": 0.02}, 60)
    small = TrainingSettings(action_hidden=[16], sensitivity_hidden=[16], activation="relu-tanh", epochs=5, patience=5)
    model = train(data, small)
    metrics = model.card.metrics
    assert metrics["n_val"] == 6 and metrics["n_train_augmented"] == 4 * metrics["n_train"]
    plain = train(data, small.model_copy(update={"augment": False}))
    assert plain.card.metrics["n_train_augmented"] == plain.card.metrics["n_train"] == 54


def test_sobolev_training_fits_the_jacobian_it_is_given():
    """With the Sobolev term Ũ's Jacobian ∂Ũ/∂x moves towards the labels' ∂r*/∂x (here of a
    clipped LQR, around the deployed gains): its held-out error falls against the same run without."""
    from workers.systems import get_system
    from workers.training import TrainingData

    wheelbot = get_system("wheelbot")
    rng = np.random.default_rng(1)
    lo, hi = np.array(wheelbot.default_region.lower), np.array(wheelbot.default_region.upper)
    states = rng.uniform(lo / 4, hi / 4, size=(300, 10))
    u0 = np.array([wheelbot.lqr_input(x) for x in states])
    eye = 1e-7 * np.eye(10)
    dx0 = np.array(
        [
            np.stack([(wheelbot.lqr_input(x + e) - wheelbot.lqr_input(x - e)) / 2e-7 for e in eye], axis=1)
            for x in states
        ]
    )
    data = TrainingData(states, u0, np.zeros((300, 2, 11)), {"system": "wheelbot", "dt": 0.02}, 300, dx0=dx0)
    nets = {
        "action_hidden": [32, 32],
        "sensitivity_hidden": [8],
        "activation": "tanh",
        "action_lr": 3e-3,
        "sensitivity_lr": 3e-3,
        "linear_skip": False,
    }
    runs = {
        w: train(data, TrainingSettings(**nets, epochs=60, patience=60, batch_size=32, sobolev_weight=w)).card.metrics
        for w in (0.0, 1.0)
    }
    assert runs[1.0]["rmse_dudx_rel"] < 0.7 * runs[0.0]["rmse_dudx_rel"]
    with pytest.raises(InvalidInputError, match="du0_dx0"):
        train(TrainingData(states, u0, data.g0, data.metadata, 300), TrainingSettings(**nets, sobolev_weight=1.0))


def test_sensitivity_smoothness_flattens_the_correction_in_the_state():
    """The penalty on ∂(G̃Δθ)/∂s: on sensitivity labels that swing with the state, G̃'s
    correction for Δθ in the bounds has a smaller slope in the state than the same run without."""
    from workers.policy import AmpcPolicy
    from workers.systems import get_system
    from workers.training import TrainingData

    wheelbot = get_system("wheelbot")
    rng = np.random.default_rng(2)
    lo, hi = np.array(wheelbot.default_region.lower), np.array(wheelbot.default_region.upper)
    states = rng.uniform(lo / 4, hi / 4, size=(300, 10))
    u0 = np.array([wheelbot.lqr_input(x) for x in states])
    swing = np.sin(40.0 * states[:, 1])[:, None, None] / wheelbot.theta_bound[None, None, :]
    g0 = 0.01 * swing * np.ones((300, 2, 11))
    data = TrainingData(states, u0, g0, {"system": "wheelbot", "dt": 0.02}, 300)
    nets = {
        "action_hidden": [8],
        "sensitivity_hidden": [32, 32],
        "activation": "tanh",
        "action_lr": 3e-3,
        "sensitivity_lr": 3e-3,
        "linear_skip": False,
    }

    def slope(weight: float) -> float:
        card = train(
            data, TrainingSettings(**nets, epochs=60, patience=60, batch_size=32, sensitivity_smoothness=weight)
        ).card
        policy, dtheta, e = AmpcPolicy(card), wheelbot.theta_bound, 1e-5 * np.eye(10)[1]
        probe = states[:50]
        return float(np.mean(np.abs((policy.sensitivity(probe + e) - policy.sensitivity(probe - e)) @ dtheta) / 2e-5))

    assert slope(100.0) < 0.5 * slope(0.0)
    with pytest.raises(InvalidInputError, match="sensitivity_smoothness"):
        TrainingSettings.parse({"sensitivity_smoothness": -1.0})


def test_relative_errors_are_measured_against_the_training_spread(dataset_dir, model):
    from workers.training.metrics import held_out_metrics

    data = load_training_data(dataset_dir)
    two = slice(0, 2)
    spread = (float(data.u0.std()), data.g0.std(axis=(0, 1)))  # of the training labels
    tiny = held_out_metrics(model.card, data.states[two], data.u0[two], data.g0[two], spread)
    assert tiny["rmse_u_rel"] == pytest.approx(tiny["rmse_u"] / data.u0.std())
    # against one held-out row's own spread (none) the same kind of error looks arbitrarily large
    alone = held_out_metrics(model.card, data.states[:1], data.u0[:1], data.g0[:1])
    assert alone["rmse_u"] > 0  # a network trained for a few epochs does not hit a sample exactly
    assert alone["rmse_u_rel"] == pytest.approx(alone["rmse_u"] / 1e-12)


def test_a_warm_start_begins_where_its_model_ended_and_refuses_another_shape(dataset_dir, model):
    """A training from a model keeps its normalisation and starts from its weights: one epoch at a
    tiny learning rate ends where the model was, while a fresh one epoch is far off, and one that
    makes it worse keeps where it began; a model of
    other networks or another system cannot start it (InvalidInputError on init_model)."""
    data = load_training_data(dataset_dir)
    one = SMALL_NETS.model_copy(update={"epochs": 1, "patience": 1, "action_lr": 1e-9, "sensitivity_lr": 1e-9})
    warm = train(data, one, init=model.card)
    fresh = train(data, one)
    assert np.array_equal(warm.card.normalisation.input_scale, model.card.normalisation.input_scale)
    assert warm.card.metrics["rmse_u"] == pytest.approx(model.card.metrics["rmse_u"], rel=1e-3)
    theta = np.asarray(model.card.theta_nominal) * 1.2  # through G̃ too

    def gap(card) -> float:
        return max(
            float(np.abs(AmpcPolicy(card)(x, theta) - AmpcPolicy(model.card)(x, theta)).max()) for x in data.states[:20]
        )

    assert gap(warm.card) < 1e-3 < 0.1 < gap(fresh.card)
    # where it starts is a candidate of the early stopping: an epoch that wrecks it is not kept
    wild = train(data, one.model_copy(update={"action_lr": 0.5, "sensitivity_lr": 0.5}), init=model.card)
    assert gap(wild.card) == 0.0
    with pytest.raises(InvalidInputError) as exc:
        train(data, one.model_copy(update={"action_hidden": [16, 16]}), init=model.card)
    assert exc.value.field == "init_model" and "action network" in str(exc.value)
    with pytest.raises(InvalidInputError) as exc:
        train(data, one, init=replace(model.card, system="pendulum"))
    assert exc.value.field == "init_model"


def test_revalidate_card_writes_a_validated_model_with_every_artifact(tmp_path):
    """scripts/revalidate-card.py --out (how a campaign's model is shipped): the card's networks,
    its validation on the test plants, and the weights, ONNX and C rebuilt from the card."""
    import sys
    from pathlib import Path

    import onnxruntime as ort
    import torch

    from services.model_store import ARTIFACT_FILES
    from workers.training.networks import torch_network

    root = Path(__file__).resolve().parents[1]
    script = [sys.executable, str(root / "scripts" / "revalidate-card.py")]
    source, out = root / "models" / "cartpole", tmp_path / "shipped"
    done = subprocess.run([*script, str(source), "--instances", "2", "--out", str(out)], timeout=600)
    assert done.returncode == 0
    assert all((out / name).is_file() for name in (*ARTIFACT_FILES, "model.json"))
    card, original = load_model_card(out), load_model_card(source)
    for net in ("action_net", "sensitivity_net"):
        assert card.to_json()[net] == original.to_json()[net]
    assert card.validation["instance_set"] == "test" and card.validation["instances_theta_nominal"]["episodes"] == 2
    weights = torch.load(out / "weights.pt")
    for name, net in (("action", card.action_net), ("sensitivity", card.sensitivity_net)):
        for key, value in torch_network(net).state_dict().items():
            assert torch.equal(weights[name][key], value)
    policy = AmpcPolicy(card)
    rng = np.random.default_rng(3)
    states, thetas = rng.normal(size=(5, 4)), policy.theta_nominal + 0.1 * rng.normal(size=(5, card.n_theta))
    got = ort.InferenceSession(str(out / "model.onnx")).run(None, {"state": states, "theta": thetas})[0]
    np.testing.assert_allclose(got, [policy(s, t) for s, t in zip(states, thetas, strict=True)], atol=1e-9)
    for bad, reason in ((["--instances", "0"], "at least 1"), ([], "has no model.json")):
        where = str(tmp_path) if not bad else str(source)
        wrong = subprocess.run([*script, where, *bad], capture_output=True, text=True, timeout=300)
        assert wrong.returncode == 2 and reason in wrong.stderr
