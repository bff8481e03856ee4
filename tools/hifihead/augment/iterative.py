"""Stochastic iterative 3DMM construction (paper, Algorithm 1), and direct PCA baselines.

The augmented dataset is virtual: a callable ``models(indices) -> (B, V, 3)`` computes any
member 0..M-1 on demand, and ``mirror_of(i)`` names a member's mirror image. Only the model
set S (a few thousand shapes) and one test batch are ever in memory.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

Models = Callable[[Sequence[int]], np.ndarray]


@dataclass
class Basis:
    """A PCA shape model: ``x ~ mean + components^T c`` over flattened shapes (D = 3V).

    mean: (D,); components: (K, D) orthonormal rows; sigma: (K,) standard deviation of the
    training set along each component (metres).
    """

    mean: np.ndarray
    components: np.ndarray
    sigma: np.ndarray

    @property
    def k(self) -> int:
        return len(self.components)

    def truncated(self, k: int) -> "Basis":
        return Basis(self.mean, self.components[:k], self.sigma[:k])

    def scaled(self, n_vertices: int) -> np.ndarray:
        """Components as (K, V, 3) offsets of one standard deviation (unit coefficients)."""
        return (self.components * self.sigma[:, None]).reshape(self.k, n_vertices, 3)


def _basis_from_gram(x, gram: np.ndarray, variance: float, max_components: int | None,
                     offset: np.ndarray | None = None) -> Basis:
    """PCA of rows x (n, D) given their raw Gram matrix x x^T (n, n): centre it, take its
    eigenvectors (the left singular vectors), map them to components. Economy: n << D.

    x: an (n, D) array, or a list of row blocks (n_i, D) that stack to it (any float dtype:
    products are taken block by block in float64); offset: (D,) added to the mean, when the
    rows are stored relative to it.
    """
    blocks = x if isinstance(x, list) else [x]
    n = int(sum(len(b) for b in blocks))
    d = blocks[0].shape[1]
    mean = sum(np.asarray(b, np.float64).sum(axis=0) for b in blocks) / n
    r = gram.mean(axis=0)
    gc = gram - r[None, :] - r[:, None] + r.mean()        # = (x - mean)(x - mean)^T
    total = max(float(np.trace(gc)), 0.0)                 # the sum of all eigenvalues
    if max_components is not None and max_components < n:
        # only the top max_components eigenpairs can be kept, and the variance fraction
        # needs only them and the trace: LAPACK syevr forms just those eigenvectors
        from scipy.linalg import eigh
        evals, evecs = eigh(gc, subset_by_index=[n - max_components, n - 1], driver="evr",
                            overwrite_a=True, check_finite=False)
    else:
        evals, evecs = np.linalg.eigh(gc)
    del gc
    order = np.argsort(evals)[::-1]
    evals, evecs = np.clip(evals[order], 0.0, None), evecs[:, order]
    full_mean = mean if offset is None else mean + offset
    if total <= 0:
        return Basis(full_mean, np.zeros((0, d)), np.zeros(0))
    k = int(np.searchsorted(np.cumsum(evals) / total, variance - 1e-12) + 1)
    k = min(k, int((evals > total * 1e-12).sum()))
    if max_components is not None:
        k = min(k, max_components)
    s = np.sqrt(evals[:k])
    # right singular vectors from the left ones; (x - mean) = x - 1 mean^T, expanded so the
    # centred copy of x is never made
    comps = -np.outer(evecs[:, :k].sum(axis=0), mean)
    i = 0
    for b in blocks:
        comps += evecs[i:i + len(b), :k].T @ np.asarray(b, np.float64)
        i += len(b)
    comps /= s[:, None]
    return Basis(full_mean, comps, s / np.sqrt(max(n - 1, 1)))


def pca(shapes: np.ndarray, variance: float = 0.999, max_components: int | None = None) -> Basis:
    """PCA of (n, V, 3) or (n, D) shapes keeping the fewest components whose cumulative
    explained variance reaches ``variance`` (and at most ``max_components``)."""
    x = np.asarray(shapes, np.float64).reshape(len(shapes), -1)
    return _basis_from_gram(x, x @ x.T, variance, max_components)


class ModelSet:
    """The growing model set S of Algorithm 1 and its Gram matrix, updated by the new rows
    only (PCA then costs O(n^2) + one (n, n) eigen-decomposition, not a fresh O(n^2 D)
    product every iteration).

    Memory: the rows (n, D) are kept as float32 offsets from the initial set's mean (a few
    mm, so float32 loses ~1e-9 m), in blocks that are never copied when the set grows; the
    Gram matrix (n, n) is float64 (its centring subtracts large terms) and grows by a quarter
    of its size at a time. At 5,350 models of 6,706 vertices: 0.43 GB of rows, 0.23 GB of
    Gram, where float64 rows in a doubling buffer come to 1.0 GB at capacity 6,400 plus the
    0.5 GB copied while growing (computed, not measured).
    """

    _BLOCK = 512          # rows per float64 product when updating the Gram matrix

    def __init__(self, shapes: np.ndarray):
        x = np.asarray(shapes, np.float64).reshape(len(shapes), -1)
        self.offset = x.mean(axis=0)
        self._blocks: list[np.ndarray] = []
        self._g = np.zeros((0, 0))
        self.n = 0
        self.add(shapes)

    def add(self, shapes: np.ndarray) -> None:
        y = (np.asarray(shapes, np.float64).reshape(len(shapes), -1) - self.offset).astype(np.float32)
        n, m = self.n, len(y)
        if n + m > len(self._g):
            cap = max(n + m, len(self._g) + len(self._g) // 4)
            g = np.empty((cap, cap))
            g[:n, :n] = self._g[:n, :n]
            self._g = g
        self._blocks.append(y)
        y64 = y.astype(np.float64)
        # cross products (n + m, m) with the stored rows, a block at a time in float64
        i = 0
        for b in self._blocks:
            for j in range(0, len(b), self._BLOCK):
                part = np.asarray(b[j:j + self._BLOCK], np.float64) @ y64.T
                self._g[i:i + len(part), n:n + m] = part
                self._g[n:n + m, i:i + len(part)] = part.T
                i += len(part)
        self.n = n + m

    @property
    def rows(self) -> np.ndarray:
        """(n, D) float64 copy of the set (for inspection; the algorithm never needs it)."""
        return np.concatenate(self._blocks).astype(np.float64) + self.offset

    def pca(self, variance: float = 0.999, max_components: int | None = None) -> Basis:
        return _basis_from_gram(self._blocks, self._g[:self.n, :self.n], variance, max_components,
                                offset=self.offset)


def fit_errors(basis: Basis, shapes: np.ndarray) -> np.ndarray:
    """Mean per-vertex distance (n,), metres, of each shape (n, V, 3) to its least-squares
    projection onto the basis (orthonormal components: projection = B^T B (x - mean))."""
    x = np.asarray(shapes, np.float64)
    n, v = x.shape[0], x.shape[1]
    d = x.reshape(n, -1) - basis.mean
    r = d - (d @ basis.components.T) @ basis.components
    return np.linalg.norm(r.reshape(n, v, 3), axis=2).mean(axis=1)


def batched_errors(basis: Basis, models: Models, indices: Sequence[int], batch: int = 250) -> np.ndarray:
    """fit_errors over generated models, ``batch`` at a time."""
    out = [fit_errors(basis, models(indices[i:i + batch])) for i in range(0, len(indices), batch)]
    return np.concatenate(out) if out else np.zeros(0)


@dataclass
class Result:
    basis: Basis
    log: list[dict[str, Any]] = field(default_factory=list)
    set_size: int = 0
    converged_outer: int = 0


def construct(initial: np.ndarray, models: Models, n_models: int, mirror_of: Callable[[int], int],
              seed: int = 0, test_size: int = 1000, add: int = 25, variance: float = 0.999,
              max_components: int = 500, threshold: float = 0.0, max_inner: int = 20,
              max_outer: int | None = None, batch: int = 250,
              report: Callable[[dict[str, Any]], None] | None = None) -> Result:
    """Algorithm 1: grow the model set S from ``initial`` (S0, V, 3) with the worst-fitted
    generated models (and their mirrors) until every test set's added models fit to within
    ``threshold`` (metres, median of the ``add`` worst errors).

    Outer loop: test sets of ``test_size`` indices sampled without replacement from
    0..n_models-1 until the whole dataset has been sampled (or ``max_outer`` sets). Inner loop
    (at most ``max_inner`` passes): PCA of S at ``variance`` (capped at ``max_components``),
    fit the test set, add the ``add`` worst and their mirrors (a model may be added again).
    Returns the PCA of the final S and one log entry per inner iteration; ``report`` is called
    with each entry as it is made.
    """
    rng = np.random.default_rng(seed)
    model_set = ModelSet(initial)
    order = rng.permutation(n_models)
    n_outer = -(-n_models // test_size)
    if max_outer is not None:
        n_outer = min(n_outer, max_outer)
    result = Result(basis=model_set.pca(variance, max_components))
    for outer in range(n_outer):
        test = order[outer * test_size:(outer + 1) * test_size]
        # generated once per test set, not once per inner pass (float32: 80 MB at n = 1000)
        test_shapes = np.concatenate([models(test[i:i + batch]).astype(np.float32)
                                      for i in range(0, len(test), batch)])
        for inner in range(max_inner):
            size = model_set.n
            basis = model_set.pca(variance, max_components)
            err = np.concatenate([fit_errors(basis, test_shapes[i:i + batch])
                                  for i in range(0, len(test), batch)])
            worst = np.argsort(err)[::-1][:add]
            picked = [int(i) for i in test[worst]]
            xi = float(np.median(err[worst]))
            added = picked + [mirror_of(i) for i in picked]
            model_set.add(models(added))
            entry = {"outer": outer, "inner": inner, "set_size": size, "components": basis.k,
                     "median_error_mm": xi * 1e3, "test_mean_error_mm": float(err.mean() * 1e3),
                     "test_max_error_mm": float(err.max() * 1e3), "added": picked,
                     "set_size_after": model_set.n}
            result.log.append(entry)
            if report is not None:
                report(entry)
            if xi <= threshold:
                result.converged_outer += 1
                break
    result.basis = model_set.pca(variance, max_components)
    result.set_size = model_set.n
    return result


def pca_sources(sources: np.ndarray, variance: float = 0.999, max_components: int | None = None) -> Basis:
    """Baseline: direct PCA of the S sources (at most S - 1 components)."""
    return pca(sources, variance, max_components)


def pca_sample(models: Models, n_models: int, count: int, seed: int = 0, variance: float = 0.999,
               max_components: int | None = None) -> Basis:
    """Baseline: direct PCA of ``count`` generated models drawn without replacement."""
    idx = np.random.default_rng(seed).choice(n_models, size=min(count, n_models), replace=False)
    return pca(models([int(i) for i in idx]), variance, max_components)


def error_curve(basis: Basis, shapes: np.ndarray, ks: Sequence[int]) -> dict[int, float]:
    """Mean fitting error (metres) of shapes (n, V, 3) with the first k components, per k."""
    return {int(k): float(fit_errors(basis.truncated(min(k, basis.k)), shapes).mean()) for k in ks}
