"""bench/inference.py: its untrained models of every system and its C harness agree with torch."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from workers.policy import AmpcPolicy
from workers.systems import get_system, system_names
from workers.training.networks import torch_policy

BENCH = Path(__file__).resolve().parents[1] / "bench" / "inference.py"
spec = importlib.util.spec_from_file_location("bench_inference", BENCH)
inference = importlib.util.module_from_spec(spec)
spec.loader.exec_module(inference)


@pytest.mark.parametrize("name", system_names())
def test_untrained_model_and_c_harness_agree_with_torch(name):
    system = get_system(name)
    card = inference.untrained_card(system)
    nets = system.networks
    assert card.action_net.hidden == nets.action.hidden and card.action_net.activation == nets.action.activation
    assert card.sensitivity_net.hidden == nets.sensitivity.hidden
    assert card.structure == system.policy_structure and card.control_dt == (system.policy_dt or system.ocp_settings.dt)
    states, thetas = inference.check_states(card, system, n=8)
    ref = torch_policy(card)(torch.from_numpy(states), torch.from_numpy(thetas)).detach().numpy()
    c_u, med, p99 = inference.run_c(card, states, thetas)
    np.testing.assert_allclose(c_u, ref, atol=1e-9)
    pol = AmpcPolicy(card)
    np.testing.assert_allclose([pol(s, t) for s, t in zip(states, thetas, strict=True)], ref, atol=1e-9)
    assert 0 < med <= p99


def test_a_model_of_another_system_is_refused():
    with pytest.raises(SystemExit) as exc:
        inference.main(["--system", "wheelbot", "--model", str(inference.SHIPPED)])
    assert exc.value.code == 2
