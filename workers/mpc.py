"""The receding-horizon MPC as a policy: the exact controller the networks approximate, run in
closed loop like any other policy."""

from __future__ import annotations

import numpy as np

from workers.ocp import ParametricOcp
from workers.solve import OcpSolution, solve_continued, solve_ocp


class MpcPolicy:
    """The receding-horizon MPC at a given θ: the exact controller the networks approximate.

    Each call starts IPOPT from the previous solution shifted by one interval (the standard
    real-time continuation, :func:`workers.solve.solve_continued`); if that start fails, it
    follows the system's homotopy from the same start, and only then falls back to the full
    multi-start. ``previous`` is the last call's solution (with its timing) and ``continued``
    whether it came from the continuation.
    """

    def __init__(self, ocp: ParametricOcp, theta: np.ndarray | None = None, seed: int = 0) -> None:
        self.ocp = ocp
        self.theta = ocp.system.theta_nominal if theta is None else np.asarray(theta, dtype=float)
        self.seed = seed
        self.previous: OcpSolution | None = None
        self.continued = False
        self.fallbacks = 0
        """How many steps needed the multi-start because the shifted start failed."""

    def __call__(self, x: np.ndarray) -> np.ndarray:
        sol = None
        if self.previous is not None:
            sol = solve_continued(self.ocp, x, self.theta, self.previous)
        self.continued = sol is not None and sol.converged
        if not self.continued:
            self.fallbacks += self.previous is not None
            sol = solve_ocp(self.ocp, x, self.theta, seed=self.seed)
        self.previous = sol
        return self.ocp.layout.split(sol.w)[1][0]  # type: ignore[union-attr]
