"""The samples a training fits: the ok rows of the datasets (:class:`TrainingData`), their
mirror images under the system's symmetries built on demand (:class:`MirroredSamples`), and
column moments fed chunk by chunk (:class:`Moments`), so that nothing the size of the augmented
set is ever materialised."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workers.errors import DatasetError
from workers.systems import System


@dataclass
class TrainingData:
    """The ok samples of a dataset: states (M, nx), u0 (M, nu), g0 (M, nu, n_theta), and
    dx0 (M, nu, nx) = ∂u*_0/∂x0 where every dataset stores it (schema 2 and later), else None."""

    states: np.ndarray
    u0: np.ndarray
    g0: np.ndarray
    metadata: dict
    n_rows_total: int
    n_shards: int = 0
    """Committed shards read (of all datasets together)."""
    dx0: np.ndarray | None = None


class MirroredSamples:
    """Training samples followed by their images under each of the system's symmetries S, as
    virtual rows built on demand: row k·M + b is sample b under symmetry k (k = 0: itself), with
    states S s, inputs S_u u*, sensitivities S_u ∂u*/∂θ (θ itself does not change) and the free
    states redrawn uniformly in the region. Nothing of size (1 + n_sym)·M is ever materialised:
    at the paper's 3.5 M wheelbot rows the images alone would be 3.4 GB.

    states, u0, g0: (R, nx), (R, nu), (R, nu, n_theta) arrays of which ``index`` (M,) picks the
    samples (default all R), so a split needs no copy; ``rows`` (idx) → arrays of len(idx) rows.
    dx0: (R, nu, nx) ∂u*_0/∂x0 or None; its image is S_u (∂u*_0/∂x0) S (``jacobians``).
    """

    def __init__(
        self,
        states: np.ndarray,
        u0: np.ndarray,
        g0: np.ndarray,
        system: System,
        rng: np.random.Generator,
        region: tuple[tuple[float, ...], tuple[float, ...]],
        symmetric: bool = True,
        index: np.ndarray | None = None,
        dx0: np.ndarray | None = None,
    ) -> None:
        self.states, self.u0, self.g0, self.dx0 = states, u0, g0, dx0
        self.index = np.arange(len(states)) if index is None else np.asarray(index)
        self.n = len(self.index)
        syms = system.symmetries if symmetric else ()
        self.state_signs = np.array([np.ones(system.nx)] + [s for s, _ in syms], dtype=float)
        self.input_signs = np.array([np.ones(u0.shape[1])] + [u for _, u in syms], dtype=float)
        self.free_states = list(system.free_states) if syms else []
        lo, hi = np.asarray(region[0], dtype=float), np.asarray(region[1], dtype=float)
        # per image the free states' redraws, (n_sym, n_free, M): 8 bytes per image and free state
        self.free_values = np.array(
            [[rng.uniform(lo[i], hi[i], self.n) for i in self.free_states] for _ in syms]
        ).reshape(len(syms), len(self.free_states), self.n)

    def __len__(self) -> int:
        return len(self.state_signs) * self.n

    def rows(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(states (m, nx), u0 (m, nu), g0 (m, nu, n_theta)) of virtual rows ``idx`` (m,)."""
        k, b = np.divmod(np.asarray(idx), self.n)
        rows = self.index[b]
        x = self.states[rows] * self.state_signs[k]
        image = k > 0
        for j, i in enumerate(self.free_states):
            x[image, i] = self.free_values[k[image] - 1, j, b[image]]
        su = self.input_signs[k]
        return x, self.u0[rows] * su, self.g0[rows] * su[:, :, None]

    def jacobians(self, idx: np.ndarray) -> np.ndarray:
        """∂u*_0/∂x0 (m, nu, nx) of virtual rows ``idx``: u' = S_u u*(S x) gives S_u J S."""
        if self.dx0 is None:
            raise DatasetError("du0_dx0", "the datasets do not store ∂u*_0/∂x0 (schema 1)")
        k, b = np.divmod(np.asarray(idx), self.n)
        return self.dx0[self.index[b]] * self.input_signs[k][:, :, None] * self.state_signs[k][:, None, :]


class Moments:
    """Column means and population standard deviations of rows fed chunk by chunk (Chan et al.'s
    pairwise update), equal to ``mean(0)``/``std(0)`` of the concatenation up to rounding."""

    def __init__(self) -> None:
        self.count, self.mean, self.m2 = 0, 0.0, 0.0

    def add(self, rows: np.ndarray) -> None:
        n, mean = len(rows), rows.mean(0)
        delta, total = mean - self.mean, self.count + n
        self.m2 = self.m2 + ((rows - mean) ** 2).sum(0) + delta**2 * self.count * n / total
        self.mean = self.mean + delta * n / total
        self.count = total

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.m2 / self.count)


STATS_CHUNK_ROWS = 65536
"""Virtual training rows per chunk of the normalisation pass over :class:`MirroredSamples`."""
