"""Moving ICT's expression shapes onto another head of the same topology.

Two ways, both giving per-vertex offsets (K, N, 3) from the target's neutral:

- additive: ICT's offsets as they are (the model's own basis: ``mean + identity + expression``);
- deformation transfer (Sumner & Popovic 2004) over the skin's triangles: each target
  triangle's Jacobian should equal the source triangle's deformation gradient Q_j (computed
  with Sumner's fourth vertex along the normal), restricted to the target triangle's plane:

      min_u  sum_j A_j || J_j(x + u) - Q_j P_j ||_F^2

  (A_j the target triangle's area, P_j the projector onto its plane). The normal equations
  are L u = sum_j A_j (Q_j - I) g_ij (L the cotangent Laplacian of the target neutral, g_ij
  the gradient of vertex i's hat function on triangle j): one sparse factorisation of L for
  all shapes and coordinates, one solve with 3K right-hand sides. Vertices that no ICT shape
  moves (back of the head, neck) are held fixed, which also fixes the translation.

The parts that ride on the lids (lashes, lacrimal, occlusion, blend) take ICT's offsets plus
the skin's correction (transferred minus additive) at their nearest skin vertices.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

STILL_M = 1e-6      # a vertex moved less than this by every source shape is held fixed
NEIGHBOURS = 4      # skin vertices that carry an attached vertex


def _frames(v: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Sumner's per-triangle frames (F, 3, 3): columns v1-v0, v2-v0, n / sqrt(|n|)."""
    a, b, c = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
    e1, e2 = b - a, c - a
    n = np.cross(e1, e2)
    n = n / np.sqrt(np.linalg.norm(n, axis=1, keepdims=True))
    return np.stack([e1, e2, n], axis=2)


def hat_gradients(v: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gradients (F, 3, 3) of the three hat functions of each triangle (row i: vertex i's,
    in the triangle's plane) and the areas (F,)."""
    a, b, c = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
    e = np.stack([b - a, c - a], axis=2)                      # (F, 3, 2)
    pinv = np.linalg.solve(np.einsum("fki,fkj->fij", e, e), np.transpose(e, (0, 2, 1)))  # (F, 2, 3)
    d = np.array([[-1.0, -1.0], [1.0, 0.0], [0.0, 1.0]])
    area = 0.5 * np.linalg.norm(np.cross(e[:, :, 0], e[:, :, 1]), axis=1)
    return np.einsum("ik,fkj->fij", d, pinv), area


_SUBSTITUTE = None


def _substitute(indptr, indices, data, b, lower):
    """In place: b <- T^-1 b for a CSR triangular T (unit diagonal when lower), b (n, k).
    numba-compiled on first use (the additive rig never pays for importing numba)."""
    global _SUBSTITUTE
    if _SUBSTITUTE is None:
        import numba

        _SUBSTITUTE = numba.njit(cache=True)(_substitute_py)
    _SUBSTITUTE(indptr, indices, data, b, lower)


def _substitute_py(indptr, indices, data, b, lower):
    n, k = b.shape
    rows = range(n) if lower else range(n - 1, -1, -1)
    for i in rows:
        diag = 1.0
        for p in range(indptr[i], indptr[i + 1]):
            j = indices[p]
            if j == i:
                diag = data[p]
            elif (j < i) == lower:
                c = data[p]
                for q in range(k):
                    b[i, q] -= c * b[j, q]
        if not lower:
            for q in range(k):
                b[i, q] /= diag


@dataclass
class Factor:
    """Sparse LU (SuperLU, symmetric mode) whose solve takes all right-hand sides at once
    (SuperLU's own solve goes column by column, ~10x slower for 150 columns)."""

    lower: sparse.csr_matrix
    upper: sparse.csr_matrix
    perm_r: np.ndarray
    perm_c: np.ndarray

    @classmethod
    def of(cls, a: sparse.spmatrix) -> "Factor":
        lu = splu(a.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                  options={"SymmetricMode": True})
        return cls(lu.L.tocsr(), lu.U.tocsr(), lu.perm_r, lu.perm_c)

    def solve(self, b: np.ndarray) -> np.ndarray:
        """x (n, k) with A x = b (n, k)."""
        y = np.empty_like(b, dtype=np.float64)
        y[self.perm_r] = b
        for t, lower in ((self.lower, True), (self.upper, False)):
            _substitute(t.indptr, t.indices, t.data, y, lower)
        return y[self.perm_c]


@dataclass
class DeformationTransfer:
    """A factorised transfer onto one target neutral (built by :func:`prepare`)."""

    triangles: np.ndarray      # (F, 3) skin triangles
    grads: np.ndarray          # (F, 3, 3)
    area: np.ndarray           # (F,)
    scatter: sparse.csr_matrix # (N, 3F): triangle corners -> vertices
    free: np.ndarray           # (M,) vertex ids solved for
    solver: "Factor"           # L restricted to the free vertices, factorised
    n_vertices: int

    def solve(self, source_ref: np.ndarray, source_shapes: np.ndarray) -> np.ndarray:
        """Offsets (K, N, 3) on the target for source shapes (K, N, 3) (positions) deformed
        from ``source_ref`` (N, 3); zero off the skin and on the held vertices."""
        inv_ref = np.linalg.inv(_frames(source_ref, self.triangles))
        k = len(source_shapes)
        q = _frames(np.asarray(source_shapes, np.float64).reshape(-1, 3), np.concatenate(
            [self.triangles + s * self.n_vertices for s in range(k)])).reshape(k, -1, 3, 3)
        q = q @ inv_ref - np.eye(3)                                            # (K, F, 3, 3)
        c = np.einsum("f,kfab,fib->fika", self.area, q, self.grads)           # (F, 3 corners, K, 3)
        rhs = self.scatter @ c.reshape(-1, 3 * k)                              # (N, 3K)
        u = np.zeros((self.n_vertices, 3 * k))
        u[self.free] = self.solver.solve(rhs[self.free])
        return u.reshape(self.n_vertices, k, 3).transpose(1, 0, 2)


def prepare(target_ref: np.ndarray, triangles: np.ndarray, held: np.ndarray) -> DeformationTransfer:
    """Factorise the transfer onto ``target_ref`` (N, 3) over ``triangles`` (F, 3); ``held``
    (N,) bool marks vertices kept at their neutral position (at least one per component)."""
    v = np.asarray(target_ref, np.float64)
    n = len(v)
    g, area = hat_gradients(v, triangles)
    w = np.einsum("f,fia,fja->fij", area, g, g)                          # (F, 3, 3)
    rows = np.repeat(triangles, 3, axis=1).ravel()
    cols = np.tile(triangles, (1, 3)).ravel()
    lap = sparse.coo_matrix((w.ravel(), (rows, cols)), shape=(n, n)).tocsr()
    on = np.zeros(n, bool)
    on[triangles.ravel()] = True
    free = np.flatnonzero(on & ~held)
    scatter = sparse.csr_matrix((np.ones(triangles.size), (triangles.ravel(), np.arange(triangles.size))),
                                shape=(n, triangles.size))
    return DeformationTransfer(triangles, g, area, scatter, free, Factor.of(lap[free][:, free]), n)


def still_vertices(offsets: np.ndarray) -> np.ndarray:
    """(N,) bool: vertices no source shape (K, N, 3) moves by more than STILL_M."""
    return np.abs(offsets).max(axis=(0, 2)) < STILL_M


def carry(attached: np.ndarray, skin: np.ndarray, neutral: np.ndarray, skin_field: np.ndarray) -> np.ndarray:
    """A skin field (K, N, 3) carried to the attached vertices: inverse-distance mean over
    each one's NEIGHBOURS nearest skin vertices (on the neutral). Returns (K, len(attached), 3)."""
    d, j = cKDTree(neutral[skin]).query(neutral[attached], NEIGHBOURS)
    w = 1.0 / np.maximum(d, 1e-5)
    w /= w.sum(1, keepdims=True)
    return (skin_field[:, skin[j]] * w[None, :, :, None]).sum(2)
