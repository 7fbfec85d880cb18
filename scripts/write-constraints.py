"""Write deploy/constraints.txt: the exact versions of paampc's runtime dependencies (the whole
tree below `pyproject.toml`'s dependencies, dev tools excluded) as installed in this environment,
so that the image and every cluster node install the versions the tests ran with.

    .venv/bin/python scripts/write-constraints.py      # after scripts/setup-venv.sh
"""

from __future__ import annotations

import re
from importlib.metadata import PackageNotFoundError, distribution
from pathlib import Path

from packaging.markers import default_environment
from packaging.requirements import Requirement

OUT = Path(__file__).resolve().parents[1] / "deploy" / "constraints.txt"


def _closure(root: str) -> dict[str, str]:
    env = default_environment()
    seen: dict[str, str] = {}
    visited: set[tuple[str, frozenset[str]]] = set()
    todo = [(Requirement(r), ()) for r in distribution(root).requires or [] if "extra ==" not in r]
    while todo:
        req, extras = todo.pop()
        if req.marker is not None and not any(req.marker.evaluate({**env, "extra": e}) for e in (*extras, "")):
            continue
        name = re.sub(r"[-_.]+", "-", req.name).lower()
        try:
            dist = distribution(req.name)
        except PackageNotFoundError:
            continue
        if (name, frozenset(req.extras)) in visited:
            continue
        visited.add((name, frozenset(req.extras)))
        seen[name] = dist.version.split("+")[0]  # a local label (torch's +cpu) is the index's business
        todo += [(Requirement(r), tuple(req.extras)) for r in dist.requires or []]
    return seen


def main() -> None:
    pins = _closure("paampc")
    OUT.write_text(
        "# Written by scripts/write-constraints.py from the environment the tests ran in; used by\n"
        "# deploy/Dockerfile and deploy/ray-cluster.yaml (pip install -c deploy/constraints.txt ...).\n"
        + "".join(f"{name}=={version}\n" for name, version in sorted(pins.items()))
    )
    print(f"{OUT}: {len(pins)} pins")


if __name__ == "__main__":
    main()
