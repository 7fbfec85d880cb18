"""What a robot needs: load a trained policy and evaluate π(s, θ) with numpy alone.

from api.client import load_policy
policy = load_policy("models/cartpole")          # a model directory or its model.json
u = policy(state, {"M": 0.8, "C1": -7.5})        # θ by name; omitted names stay nominal
"""

from __future__ import annotations

import json
from pathlib import Path

from workers.policy import AmpcPolicy


def load_policy(path: str | Path) -> AmpcPolicy:
    """The numpy evaluator of the model at ``path`` (directory with model.json, or the file)."""
    path = Path(path)
    file = path / "model.json" if path.is_dir() else path
    return AmpcPolicy(json.loads(file.read_text()))


__all__ = ["AmpcPolicy", "load_policy"]
