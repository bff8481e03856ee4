"""Evaluation of shape bases (paper, "Morphable Model Augmentation", Evaluation): fitting error
of held-out shapes versus the number of components, and the exact direct PCA of a whole
augmented set too large to hold as a matrix.

Direct PCA of the augmented set, exactly, by symmetry. The set is closed under mirroring
(model ``i ^ 1`` is the mirror of model ``i``), and the mirror is a signed permutation M of
the flattened coordinates (an involution). Its +1 and -1 eigenspaces have orthonormal bases
made of single coordinates and pairs ``(e_p +- f e_q) / sqrt 2``; in those coordinates a
model y and its mirror M y contribute ``y y^T + M y y^T M^T = 2 (z+ z+^T + z- z-^T)``: the
cross terms cancel, so the covariance is block diagonal, one block of about D/2 per
eigenspace. Only the even models are generated (each once), the two blocks are accumulated
with rank-k updates (BLAS syrk, float64), and each is eigen-decomposed exactly (LAPACK). The
result is the exact PCA of all M models up to floating point: no sampling, no sketch.
Cost for 100,000 models of 6,706 vertices: 50,000 generations, 2 x 50,000 x 10,059^2 flops of
syrk, two 10k x 10k symmetric matrices (0.8 GB each) and their eigen-decompositions.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from .iterative import Basis


# --- the mirror's eigenspaces ------------------------------------------------------------------

@dataclass(frozen=True)
class MirrorSplit:
    """Orthonormal coordinates adapted to the mirror M of flattened shapes (D = 3V).

    plus_p, plus_q, plus_f: coordinate ``z+_j = (y[p_j] + f_j y[q_j]) / sqrt 2`` for a pair
    (p != q), ``y[p_j]`` for a fixed coordinate (q_j = p_j, f_j = 0 marks it); minus_* alike
    with ``(y[p] - f y[q]) / sqrt 2``.
    """

    plus_p: np.ndarray
    plus_q: np.ndarray
    plus_f: np.ndarray
    minus_p: np.ndarray
    minus_q: np.ndarray
    minus_f: np.ndarray
    d: int

    def project(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, D) flattened shapes -> (B, D+) and (B, D-) coordinates."""
        return self._coords(y, self.plus_p, self.plus_q, self.plus_f, 1.0), \
            self._coords(y, self.minus_p, self.minus_q, self.minus_f, -1.0)

    @staticmethod
    def _coords(y, p, q, f, sign):
        pair = f != 0
        out = y[:, p].copy()
        out[:, pair] = (y[:, p[pair]] + sign * f[pair] * y[:, q[pair]]) / np.sqrt(2.0)
        return out

    def lift(self, u_plus: np.ndarray | None, u_minus: np.ndarray | None) -> np.ndarray:
        """Vectors in the eigenspace coordinates, (K+, D+) and (K-, D-), back to (K, D)."""
        parts = []
        for u, p, q, f, sign in ((u_plus, self.plus_p, self.plus_q, self.plus_f, 1.0),
                                 (u_minus, self.minus_p, self.minus_q, self.minus_f, -1.0)):
            if u is None or len(u) == 0:
                continue
            out = np.zeros((len(u), self.d))
            pair = f != 0
            out[:, p[~pair]] = u[:, ~pair]
            out[:, p[pair]] = u[:, pair] / np.sqrt(2.0)
            out[:, q[pair]] = sign * f[pair] * u[:, pair] / np.sqrt(2.0)
            parts.append(out)
        return np.concatenate(parts)


def mirror_split(symmetry: np.ndarray) -> MirrorSplit:
    """The split for ``mirror(v) = v[symmetry] * (-1, 1, 1)`` on (V, 3) shapes, flattened
    row-major: (M y)[3j + c] = f_c y[3 sym(j) + c] with f = (-1, 1, 1)."""
    sym = np.asarray(symmetry, np.int64)
    v = len(sym)
    if not np.array_equal(sym[sym], np.arange(v)):
        raise ValueError("the symmetry map is not an involution")
    p = np.arange(3 * v)
    q = 3 * sym[p // 3] + p % 3
    f = np.where(p % 3 == 0, -1.0, 1.0)
    first = p < q                                    # each pair once
    fixed = p == q
    plus_fixed, minus_fixed = fixed & (f > 0), fixed & (f < 0)

    def side(fixed_mask):
        pp = np.concatenate([p[first], p[fixed_mask]])
        qq = np.concatenate([q[first], p[fixed_mask]])
        ff = np.concatenate([f[first], np.zeros(int(fixed_mask.sum()))])
        return pp, qq, ff

    return MirrorSplit(*side(plus_fixed), *side(minus_fixed), d=3 * v)


# --- exact direct PCA of a mirror-closed generated set -----------------------------------------

def _syrk_into(c: np.ndarray, z: np.ndarray) -> None:
    """c (n, n) Fortran-ordered float64 += z^T z on its upper triangle (z (B, n))."""
    from scipy.linalg.blas import dsyrk
    out = dsyrk(1.0, np.asfortranarray(z.T), beta=1.0, c=c, trans=0, lower=0, overwrite_c=1)
    if out is not c:                    # dsyrk works in place on a Fortran float64 array
        c[...] = out


def _symmetrise_upper(c: np.ndarray, block: int = 1024) -> None:
    """Copy the upper triangle of c (n, n) onto the lower, a row block at a time."""
    n = len(c)
    for i in range(0, n, block):
        j = min(i + block, n)
        c[i:j, :i] = c[:i, i:j].T
        sub = c[i:j, i:j]
        c[i:j, i:j] = np.triu(sub) + np.triu(sub, 1).T


def streamed_mirror_pca(models: Callable[[Sequence[int]], np.ndarray], n_models: int, symmetry: np.ndarray,
                        reference: np.ndarray, max_components: int = 3000, batch: int = 250,
                        progress=lambda it, **kw: it) -> tuple[Basis, dict]:
    """Exact PCA of the generated models 0..n_models-1 (n_models even; model 2j + 1 the mirror
    of model 2j), generating only the even ones, in batches of ``batch``.

    models(indices) -> (B, V, 3); symmetry (V,) the mirror map; reference (V, 3) a shape the
    data is centred on while accumulating (any shape near the data: the sums are exact and
    re-centred at the end; it is symmetrised first). Returns the top ``max_components``
    components (fewer when the set spans fewer) and a summary: the total variance, the
    variance fraction kept, the eigenspace sizes.
    """
    if n_models % 2:
        raise ValueError("n_models must be even: the set is model/mirror pairs")
    split = mirror_split(symmetry)
    ref = np.asarray(reference, np.float64)
    ref = 0.5 * (ref + ref[symmetry] * np.array([-1.0, 1.0, 1.0]))      # M ref = ref
    ref = ref.reshape(-1)
    dp, dm = len(split.plus_p), len(split.minus_p)
    c_plus = np.zeros((dp, dp), order="F")
    c_minus = np.zeros((dm, dm), order="F")
    s_plus = np.zeros(dp)
    even = np.arange(0, n_models, 2)
    for i in progress(range(0, len(even), batch), desc="direct PCA (exact, streamed)",
                      total=-(-len(even) // batch)):
        y = models([int(k) for k in even[i:i + batch]]).reshape(-1, split.d) - ref
        zp, zm = split.project(y)
        _syrk_into(c_plus, zp)
        _syrk_into(c_minus, zm)
        s_plus += zp.sum(axis=0)
    _symmetrise_upper(c_plus)
    _symmetrise_upper(c_minus)
    # all models: each pair counts twice in both blocks; the mean lies in the + space
    n = n_models
    mu_plus = 2.0 * s_plus / n
    c_plus *= 2.0 / (n - 1)
    c_plus -= np.outer(mu_plus, mu_plus) * (n / (n - 1))
    c_minus *= 2.0 / (n - 1)
    total = float(np.trace(c_plus) + np.trace(c_minus))
    evals, vecs = [], []
    for c, name in ((c_plus, "plus"), (c_minus, "minus")):
        k = min(max_components, len(c))
        w, u = _top_eigh(c, k)
        evals.append(w)
        vecs.append(u.T)
    del c_plus, c_minus
    lam = np.concatenate(evals)
    side = np.concatenate([np.zeros(len(evals[0]), int), np.ones(len(evals[1]), int)])
    order = np.argsort(lam)[::-1][:max_components]
    order = order[lam[order] > total * 1e-14]
    comps = np.empty((len(order), split.d))
    for s in (0, 1):
        sel = side[order] == s
        local = order[sel] - (0 if s == 0 else len(evals[0]))
        if sel.any():
            comps[sel] = split.lift(vecs[0][local], None) if s == 0 else split.lift(None, vecs[1][local])
    mean = ref + split.lift(mu_plus[None], None)[0]
    lam = np.clip(lam[order], 0, None)
    summary = {"n_models": n_models, "generated": len(even), "total_variance_m2": total,
               "components": len(order), "kept_variance_fraction": float(lam.sum() / total) if total > 0 else 0.0,
               "dims_plus": dp, "dims_minus": dm,
               "components_plus": int((side[order] == 0).sum()), "components_minus": int((side[order] == 1).sum())}
    return Basis(mean, comps, np.sqrt(lam)), summary


def sampled_mirror_pca(models: Callable[[Sequence[int]], np.ndarray], n_models: int, n_pairs: int,
                       symmetry: np.ndarray, reference: np.ndarray, seed: int = 0, max_components: int = 3000,
                       batch: int = 250, progress=lambda it, **kw: it) -> tuple[Basis, dict]:
    """Exact PCA of a uniform random sample of ``n_pairs`` model/mirror pairs (2 n_pairs models)
    of the mirror-closed set 0..n_models-1: the estimate of its direct PCA when the whole-set
    covariance (streamed_mirror_pca, D/2-sized blocks) is too costly for the machine.

    Same eigenspace split as streamed_mirror_pca, but through the (n_pairs, n_pairs) Gram
    matrix of each block, so the cost is set by the sample, not by D. Returns the top
    ``max_components`` components and a summary (as streamed_mirror_pca's, plus the pairs).
    """
    split = mirror_split(symmetry)
    ref = np.asarray(reference, np.float64)
    ref = (0.5 * (ref + ref[symmetry] * np.array([-1.0, 1.0, 1.0]))).reshape(-1)
    pairs = np.sort(np.random.default_rng(seed).choice(n_models // 2, size=n_pairs, replace=False))
    zp, zm = [], []
    for i in progress(range(0, n_pairs, batch), desc="sampled direct PCA", total=-(-n_pairs // batch)):
        a, b = split.project(models([int(2 * j) for j in pairs[i:i + batch]]).reshape(-1, split.d) - ref)
        zp.append(a)
        zm.append(b)
    zp, zm = np.concatenate(zp), np.concatenate(zm)
    mu = zp.mean(axis=0)                # the mirror-closed sample's mean lies in the + space
    zp -= mu
    n = 2 * n_pairs
    lam, side, vecs = [], [], []
    for s, z in enumerate((zp, zm)):
        g = z @ z.T
        k = min(max_components, n_pairs)
        w, u = _top_eigh(g, k)
        keep = w > w[0] * 1e-14
        w, u = w[keep], u[:, keep]
        vecs.append((u.T @ z) / np.sqrt(w)[:, None])    # orthonormal in the block's coordinates
        lam.append(2.0 * w / (n - 1))                   # each pair counts twice
        side.append(np.full(len(w), s))
    total = float(2.0 * ((zp ** 2).sum() + (zm ** 2).sum()) / (n - 1))
    del zp, zm
    lam_all, side_all = np.concatenate(lam), np.concatenate(side)
    order = np.argsort(lam_all)[::-1][:max_components]
    comps = np.empty((len(order), split.d))
    offset = [0, len(lam[0])]
    for s in (0, 1):
        sel = side_all[order] == s
        if sel.any():
            u = vecs[s][order[sel] - offset[s]]
            comps[sel] = split.lift(u, None) if s == 0 else split.lift(None, u)
    mean = ref + split.lift(mu[None], None)[0]
    lam_k = lam_all[order]
    summary = {"n_models": n_models, "sampled_pairs": n_pairs, "sampled_models": n, "seed": seed,
               "total_variance_m2": total, "components": len(order),
               "kept_variance_fraction": float(lam_k.sum() / total) if total > 0 else 0.0,
               "dims_plus": len(split.plus_p), "dims_minus": len(split.minus_p),
               "components_plus": int((side_all[order] == 0).sum()),
               "components_minus": int((side_all[order] == 1).sum())}
    return Basis(mean, comps, np.sqrt(lam_k)), summary


def _top_eigh(c: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k largest eigenpairs (k,), (n, k) of a symmetric c (n, n), largest first; c is
    overwritten (LAPACK syevr on the subset: the tridiagonal reduction is exact, only the
    eigenvectors asked for are formed)."""
    from scipy.linalg import eigh
    n = len(c)
    w, u = eigh(c, subset_by_index=[n - k, n - 1], driver="evr", overwrite_a=True, check_finite=False)
    return w[::-1], u[:, ::-1]


# --- fitting held-out shapes ------------------------------------------------------------------

def _kabsch_batch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-shape rotations (B, 3, 3) and translations (B, 3) with R src_b + t ~ dst_b;
    src, dst (B, V, 3). No scale, no reflection."""
    cs, cd = src.mean(axis=1), dst.mean(axis=1)
    h = np.einsum("bvi,bvj->bij", src - cs[:, None], dst - cd[:, None])
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.einsum("bji,bkj->bik", vt, u)))
    fix = np.ones((len(src), 3))
    fix[:, 2] = d
    r = np.einsum("bji,bj,bkj->bik", vt, fix, u)
    return r, cd - np.einsum("bij,bj->bi", r, cs)


def _rotation_vector(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (B, 3, 3) of rotation vectors (B, 3) (Rodrigues)."""
    theta = np.linalg.norm(w, axis=1)
    k = w / np.maximum(theta, 1e-300)[:, None]
    kx = np.zeros((len(w), 3, 3))
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    kx -= kx.transpose(0, 2, 1)
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    return np.eye(3) + s * kx + (1 - c) * kx @ kx


def fit(basis: Basis, shapes: np.ndarray, k: int, iterations: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Joint rigid alignment and least-squares fit with the first k components.

    shapes (B, V, 3), metres, any rigid pose. Minimises ||R x + t - mean - B^T c|| over the
    rotation R, translation t and coefficients c: a Kabsch alignment onto the mean first, then
    Gauss-Newton steps on (R, t) with c eliminated (orthonormal components: for a pose, the
    best c is the projection, so the pose minimises the residual's part outside the basis's
    span). Alternating alignment and projection instead converges slowly when the basis holds
    rigid-like directions (the augmentation's +-1 degree rotations); the joint solve does not.
    Returns the per-vertex distances (B, V), metres, between the aligned shape and its fit,
    and the fits (B, V, 3).
    """
    x = np.asarray(shapes, np.float64)
    b, v = x.shape[:2]
    comps = basis.components[:k]
    mean = basis.mean.reshape(v, 3)
    r, t = _kabsch_batch(x, np.broadcast_to(mean, x.shape))
    aligned = np.einsum("bij,bvj->bvi", r, x) + t[:, None]
    centre = mean.mean(axis=0)
    eye = np.eye(3)
    for _ in range(iterations):
        p = aligned - centre
        # Jacobian (B, D, 6) of the aligned shape w.r.t. a small rotation about the centre
        # (columns e_a x p) and a translation
        jac = np.empty((b, v, 3, 6))
        jac[..., :3] = np.cross(eye[None, None, :, :], p[:, :, None, :]).transpose(0, 1, 3, 2)
        jac[..., 3:] = eye
        jac = jac.reshape(b, 3 * v, 6)
        d = aligned.reshape(b, -1) - basis.mean
        # P = I - B^T B: J^T P J = J^T J - (B J)^T (B J), J^T P d likewise, so one product
        # with the basis, B [J | d] (B, k, 7), is all an iteration needs
        jd = np.concatenate([jac, d[..., None]], axis=2)            # (B, D, 7)
        c = comps @ jd                                               # (B, k, 7)
        full = jd.transpose(0, 2, 1) @ jd - c.transpose(0, 2, 1) @ c   # (B, 7, 7)
        a, g = full[:, :6, :6], full[:, :6, 6]
        a += np.eye(6) * (1e-12 * np.trace(a, axis1=1, axis2=2)[:, None, None] + 1e-30)
        step = -np.linalg.solve(a, g[..., None])[..., 0]
        rot = _rotation_vector(step[:, :3])
        aligned = np.einsum("bij,bvj->bvi", rot, p) + centre + step[:, None, 3:]
    d = aligned.reshape(b, -1) - basis.mean
    recon = (basis.mean + (d @ comps.T) @ comps).reshape(b, v, 3)
    return np.linalg.norm(aligned - recon, axis=2), recon


def error_curve(basis: Basis, shapes: np.ndarray, ks: Sequence[int], iterations: int = 3) -> dict[int, dict]:
    """Per k (capped at the basis size): mean over shapes of the mean per-vertex distance (mm),
    its standard deviation over shapes, and the per-shape means (mm)."""
    out = {}
    for k in ks:
        if k > basis.k:
            continue
        dist, _ = fit(basis, shapes, k, iterations)
        per = dist.mean(axis=1) * 1e3
        out[int(k)] = {"mean_mm": float(per.mean()), "std_mm": float(per.std()), "per_shape_mm": per.tolist()}
    return out


def basis_from_package(model, face: np.ndarray) -> Basis:
    """A package's identity basis (K, N, 3) restricted to the face vertices (V,), as an
    orthonormal Basis (its modes are one standard deviation each: sigma = their norms).
    Modes that are not orthogonal on the face (e.g. an imported model whose modes spread
    beyond it) are orthonormalised in order (QR), sigma then being the diagonal of R."""
    ident = np.asarray(model.identity, np.float64)[:, face].reshape(len(model.identity), -1)
    mean = np.asarray(model.mean, np.float64)[face].reshape(-1)
    q, r = np.linalg.qr(ident.T)
    sign = np.sign(np.diag(r))
    sign[sign == 0] = 1
    return Basis(mean, (q * sign).T, np.abs(np.diag(r)))
