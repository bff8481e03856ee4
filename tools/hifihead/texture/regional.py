"""Regional fitting: coefficients of the regional pyramid bases from a low-resolution albedo.

Loss (the paper's, with a quadratic total variation so the minimum is one linear solve):

    L(c) = sum_texels w |I(c) - I_init|^2 + w_tv sum_neighbours |I(c)_p - I(c)_q|^2 + ridge |c|^2

with I(c) the low-resolution albedo of all regions' modes (c in standard deviations; ridge
= sigma^2 would be the MAP estimate for independent per-texel colour noise sigma). The data and
ridge terms are block-diagonal over regions; the TV term couples neighbouring regions at their
borders (and its interior part smooths where w = 0); with the data term a sum over texels the paper's
w_tv = 1e-4 barely acts, and the remaining steps between independently fitted regions are
reduced by an optional per-region smooth residual correction (``residual_correction``, in
``synthesize`` given the target; off in regional-fit by default: it also copies the de-lit
map's errors, -2.2 dB vs truth on a tuning head). Its normal matrix depends on the bases
only and is precomputed with them (``tv_normal_matrix``), so a fit costs one
(sum K_k)-square solve plus the weighted Gram matrices of the regions' low modes.
"""

from __future__ import annotations


import numpy as np

from ..arrays import float32
from .regions import OUTSIDE

W_TV = 1e-4
# The paper's 1e-3 (the MAP weight for ~0.03 independent colour noise) overfits the de-lit
# unwrap's spatially correlated errors: on two tuning heads (seed 4000, not the evaluation's)
# 0.1 raised the face PSNR vs truth 33.03 -> 34.55 and 31.32 -> 31.50 dB.
RIDGE = 0.1
FEATHER_SIGMA = 0.004      # the width (Gaussian sigma, fraction of the UV tile: 1 texel at 256, ~1.1 mm) of the
                           # ramps feather_borders makes of the steps at region borders
SHARP_REGIONS = ("brows",)  # regions whose borders are not feathered
# The lips' share of optimize's global albedo (blend_global). The de-lit unwrap is poorest in the
# lips (lip edges and the shadow under the lower lip, where optimize's mesh and SH miss the
# shading) and the lips' modes copy its errors; the global PCA albedo is smooth there but unbiased.
# Averaging the two estimates beats either: on the tuning heads (seed 4000, 4 heads) lips PSNR
# 36.84 (regional) / 37.49 (global) / 37.59 (share 0.75) dB (docs/texture.md).
GLOBAL_SHARE = {"lips": 0.75}
CORRECTION_SIGMA = 2.0      # lo texels (8 hi texels); on the demo the cheek/beard step fell from 3x the target's to 1.3x


def neighbour_pairs(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat texel index pairs (P,), (P,) of horizontal and vertical neighbours both on the charts."""
    idx = np.arange(labels.size).reshape(labels.shape)
    ok = labels != OUTSIDE
    h = ok[:, :-1] & ok[:, 1:]
    v = ok[:-1, :] & ok[1:, :]
    return (np.concatenate([idx[:, :-1][h], idx[:-1, :][v]]), np.concatenate([idx[:, 1:][h], idx[1:, :][v]]))


def _difference_blocks(bases) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """Per region k: the pairs touching it (rows_k,) and the modes' differences over them
    (len(rows_k) * 3, K_k) float32; plus the mean map's differences (P, 3)."""
    p, q = neighbour_pairs(bases.labels_lo)
    flat = bases.labels_lo.ravel()
    local = np.full(flat.size, -1, np.int64)
    mean_map = np.zeros((flat.size, 3), np.float32)
    for k, il in enumerate(bases.index_lo):
        local[il] = np.arange(len(il))
        mean_map[il] = bases.lo_part(k)[0]
    rows, blocks = [], []
    for k in range(len(bases.regions)):
        _, modes = bases.lo_part(k)                                # (n_k, 3, K)
        in_p, in_q = flat[p] == k, flat[q] == k
        r = np.flatnonzero(in_p | in_q)
        e = np.zeros((len(r), 3, modes.shape[2]), np.float32)
        sel = in_p[r]
        e[sel] += modes[local[p[r[sel]]]]
        sel = in_q[r]
        e[sel] -= modes[local[q[r[sel]]]]
        rows.append(r)
        blocks.append(e.reshape(len(r) * 3, -1))
    return rows, blocks, mean_map[p] - mean_map[q]


def tv_normal_matrix(bases) -> tuple[np.ndarray, np.ndarray]:
    """The TV term's normal matrix T (K, K) float64 over all regions' modes (in order) and
    T's linear term t (K,) from the mean: TV(c) = c^T T c + 2 t^T c + const."""
    rows, blocks, dmean = _difference_blocks(bases)
    offsets = np.concatenate([[0], np.cumsum([b.shape[1] for b in blocks])])
    T = np.zeros((offsets[-1], offsets[-1]), np.float64)
    t = np.zeros(offsets[-1], np.float64)
    for k in range(len(blocks)):
        ek = blocks[k].reshape(len(rows[k]), 3, -1)
        t[offsets[k]:offsets[k + 1]] = np.einsum("pck,pc->k", ek, dmean[rows[k]], optimize=True)
        for j in range(k, len(blocks)):
            common, ik, ij = np.intersect1d(rows[k], rows[j], assume_unique=True, return_indices=True)
            if not len(common):
                continue
            a = ek[ik].reshape(len(common) * 3, -1)
            b = blocks[j].reshape(len(rows[j]), 3, -1)[ij].reshape(len(common) * 3, -1)
            T[offsets[k]:offsets[k + 1], offsets[j]:offsets[j + 1]] = a.T.astype(np.float64) @ b
            T[offsets[j]:offsets[j + 1], offsets[k]:offsets[k + 1]] = T[offsets[k]:offsets[k + 1], offsets[j]:offsets[j + 1]].T
    return T, t


def fit_coefficients(bases, albedo_lo: np.ndarray, weight: np.ndarray, w_tv: float = W_TV,
                     ridge: float = RIDGE, region_ridge: dict[str, float] | None = None) -> dict[str, np.ndarray]:
    """Regional coefficients {region: (K_k,) float32} fitted to a low-resolution albedo.

    albedo_lo: (lo, lo, 3) float32 linear RGB; weight: (lo, lo) float32 >= 0 per texel
    confidence (0 = unknown: those texels are filled by the bases, the TV and the prior);
    region_ridge: a ridge of its own for the regions named (the others take ``ridge``).
    """
    a = np.asarray(albedo_lo, np.float32).reshape(-1, 3)
    w = np.asarray(weight, np.float32).ravel()
    if a.shape[0] != bases.lo * bases.lo or w.shape[0] != a.shape[0]:
        raise ValueError(f"albedo {np.shape(albedo_lo)} / weight {np.shape(weight)} do not match the bases' {bases.lo}")
    from ..parallel import one_blas_thread

    with one_blas_thread():            # tall-skinny GEMMs: OpenBLAS threads only spin (measured 15x slower)
        return _fit(bases, a, w, w_tv, ridge, region_ridge or {})


def with_prior(bases, albedo_lo: np.ndarray, weight: np.ndarray, prior: np.ndarray,
               prior_weight: dict[str, float]) -> tuple[np.ndarray, np.ndarray]:
    """The fit's (target, weight) with a second observation ``prior`` (lo, lo, 3) (optimize's
    global albedo) of weight ``prior_weight[region]`` per texel of each region named:
    w |I - a|^2 + l |I - g|^2 = (w + l) |I - (w a + l g) / (w + l)|^2 + const, so the fit
    itself is unchanged. Where the de-lit unwrap is poor and the global model good (the lips,
    whose unwrap is darkened by the lip line and the mouth's shadow and brightened by
    highlights, docs/texture.md) the region's modes are held near the global albedo."""
    lam = np.zeros(bases.labels_lo.shape, np.float32)
    for name, v in prior_weight.items():
        lam[bases.labels_lo == bases.regions.index(name)] = v
    w = np.asarray(weight, np.float32)
    total = w + lam
    target = (w[..., None] * albedo_lo + lam[..., None] * prior) / np.maximum(total, 1e-12)[..., None]
    return np.where(total[..., None] > 0, target, albedo_lo).astype(np.float32), total


def _fit(bases, a: np.ndarray, w: np.ndarray, w_tv: float, ridge: float,
         region_ridge: dict[str, float]) -> dict[str, np.ndarray]:
    sizes = bases.n_components
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    ridges = np.concatenate([np.full(n, region_ridge.get(name, ridge)) for name, n in zip(bases.regions, sizes)])
    lhs = w_tv * bases.tv_matrix + np.diag(ridges)
    rhs = -w_tv * bases.tv_mean
    for k, il in enumerate(bases.index_lo):
        mean, modes = bases.lo_part(k)                                   # (n, 3, K)
        wk = w[il]
        if not (wk > 0).any():
            continue
        # texels with w = 0 add nothing: no selection copy, one weighted copy and one GEMM
        B = modes.reshape(-1, sizes[k])
        wb = (modes * wk[:, None, None]).reshape(-1, sizes[k])
        s = slice(offsets[k], offsets[k + 1])
        lhs[s, s] += (wb.T @ B).astype(np.float64)
        rhs[s] += (wb.T @ (a[il] - mean).ravel()).astype(np.float64)
    c = np.linalg.solve(lhs, rhs)
    return {name: c[offsets[k]:offsets[k + 1]].astype(np.float32) for k, name in enumerate(bases.regions)}


def fitted_lo(bases, coeffs: dict[str, np.ndarray]) -> np.ndarray:
    """The low-resolution albedo (lo, lo, 3) float32 of the coefficients (0 off the charts)."""
    out = np.zeros((bases.lo * bases.lo, 3), np.float32)
    for k, name in enumerate(bases.regions):
        mean, modes = bases.lo_part(k)
        out[bases.index_lo[k]] = mean + modes @ np.asarray(coeffs[name], np.float32)
    return out.reshape(bases.lo, bases.lo, 3)


def residual_correction(bases, coeffs: dict[str, np.ndarray], albedo_lo: np.ndarray, weight: np.ndarray,
                        sigma: float = CORRECTION_SIGMA, prior: float = 0.02) -> np.ndarray:
    """The fit's smooth colour residual, per region, at high resolution (hi, hi, 3) float32.

    Each region's modes fit its texels on their own, so where the target's colour drifts
    within a region (e.g. the lower face darker near the cheeks) the fitted regions meet with
    a step at their border, which the weak TV term does not remove. The residual (target -
    fit) of each region, Gaussian-smoothed (``sigma`` lo texels) by normalised convolution
    within that region only (so a neighbour's step does not leak in; ``prior`` is a pseudo
    weight pulling the correction to 0 where the region has little data), is upsampled and
    added to that region's high-resolution texels: adjacent regions then agree with the
    (continuous) target near their border, and the bases' detail is kept.
    """
    import cv2

    res = (np.asarray(albedo_lo, np.float32) - fitted_lo(bases, coeffs)) * np.asarray(weight, np.float32)[..., None]
    out = np.zeros((bases.hi * bases.hi, 3), np.float32)
    for k in range(len(bases.regions)):
        m = (bases.labels_lo == k).astype(np.float32)
        num = cv2.GaussianBlur(res * m[..., None], (0, 0), sigma)
        den = cv2.GaussianBlur(np.asarray(weight, np.float32) * m, (0, 0), sigma)
        corr = num / (den + prior)[..., None]
        up = cv2.resize(corr, (bases.hi, bases.hi), interpolation=cv2.INTER_LINEAR).reshape(-1, 3)
        out[bases.index_hi[k]] = up[bases.index_hi[k]]
    return out.reshape(bases.hi, bases.hi, 3)


def feather_borders(bases, coeffs: dict[str, np.ndarray], sigma: float = FEATHER_SIGMA,
                    sharp: tuple[str, ...] = SHARP_REGIONS) -> np.ndarray:
    """A correction (hi, hi, 3) float32 that turns the colour steps where independently fitted
    regions meet into ramps of ~``sigma`` (a fraction of the UV tile; sigma x lo texels).

    The coefficients' low-resolution albedo L is smoothed across region borders (normalised
    Gaussian over the charts) and L's difference to it is added only in a band around the
    borders: weight b = min(1, 2 (1 - p)), p the Gaussian-weighted share (2 sigma) of a texel's
    neighbourhood that lies in its own region (1 inside, ~0.5 on a border). Inside the regions
    (b = 0) the maps are unchanged; the hi detail is kept everywhere (the correction is smooth).
    Regions named in ``sharp`` (the brows: hair ends where the region does) take no part: they
    are neither changed nor smoothed into their neighbours.
    """
    import cv2

    labels = bases.labels_lo
    sigma = sigma * bases.lo
    sharp_k = [bases.regions.index(r) for r in sharp if r in bases.regions]
    soft = (labels != OUTSIDE) & ~np.isin(labels, sharp_k)
    inside = soft.astype(np.float32)
    L = fitted_lo(bases, coeffs)
    blurred = cv2.GaussianBlur(L * inside[..., None], (0, 0), sigma) / np.maximum(
        cv2.GaussianBlur(inside, (0, 0), sigma), 1e-6)[..., None]
    share = np.zeros(labels.shape, np.float32)
    norm = np.maximum(cv2.GaussianBlur(inside, (0, 0), 2 * sigma), 1e-6)
    for k in range(len(bases.regions)):
        own = (labels == k) & soft
        share[own] = (cv2.GaussianBlur(own.astype(np.float32), (0, 0), 2 * sigma) / norm)[own]
    band = np.clip(2 * (1 - share), 0, 1) * inside
    corr = (blurred - L) * band[..., None]
    soft_hi = (bases.labels_hi != OUTSIDE) & ~np.isin(bases.labels_hi, sharp_k)
    return cv2.resize(corr, (bases.hi, bases.hi), interpolation=cv2.INTER_LINEAR) * soft_hi[..., None]


def blend_global(bases, albedo: np.ndarray, global_albedo: np.ndarray, share: dict[str, float],
                 sigma: float = 0.0) -> np.ndarray:
    """(hi, hi, 3) float32: the regional albedo with ``share[region]`` of optimize's global albedo
    (hi, hi, 3) in each region named, (1 - m) A + m G with m the regions' shares, optionally
    Gaussian-feathered across their borders (``sigma`` a fraction of the tile). Unfeathered by
    default: a ramp into the lips keeps the regional fit's lip-edge error in the border texels
    (tuning heads, share 0.75: lips 37.44 dB with sigma 0.004, 37.59 with 0)."""
    import cv2

    m = np.zeros(bases.labels_hi.shape, np.float32)
    for name, v in share.items():
        m[bases.labels_hi == bases.regions.index(name)] = v
    if sigma > 0:
        m = cv2.GaussianBlur(m, (0, 0), sigma * bases.hi)
    m = m[..., None]
    return ((1 - m) * np.asarray(albedo, np.float32) + m * np.asarray(global_albedo, np.float32)).astype(np.float32)


def synthesize(bases, coeffs: dict[str, np.ndarray], albedo_lo: np.ndarray | None = None,
               weight: np.ndarray | None = None, rows_per_chunk: int = 1 << 12,
               feather: float = FEATHER_SIGMA) -> tuple[np.ndarray, np.ndarray]:
    """High-resolution maps of regional coefficients: albedo (hi, hi, 3) float32 linear RGB
    and unit tangent-space normals (hi, hi, 3) float32; texels off the charts hold their
    nearest chart texel (as the population's maps). Region borders are feathered
    (``feather_borders`` with sigma ``feather``, a fraction of the tile; 0 = the bases' output as it is).
    With the fit's target ``albedo_lo`` and ``weight``, the albedo gets the per-region smooth
    residual (``residual_correction``)."""
    h = bases.hi
    albedo = np.zeros((h * h, 3), np.float32)
    normal = np.zeros((h * h, 3), np.float32)
    for k, name in enumerate(bases.regions):
        n_lo, ih = len(bases.index_lo[k]), bases.index_hi[k]
        c = np.asarray(coeffs[name], np.float32)
        if c.shape != (bases.basis[k].shape[1],):
            raise ValueError(f"region {name}: {c.shape} coefficients for {bases.basis[k].shape[1]} modes")
        start = 3 * n_lo
        x = bases.mean[k][start:].copy()
        # the float16 modes cast to float32 in chunks that stay in the cache (OpenCV's SIMD
        # cast, exact), then float32 GEMV: as fast as torch's half GEMV was, without torch's
        # import (1-2 s of this stage's start-up); the product rounded to float16 as that GEMV's
        # was (torch's rounding differs in 8 % of the values by one float16 step: docs/benchmarks.md)
        for a in range(0, len(x), rows_per_chunk):
            b = min(a + rows_per_chunk, len(x))
            m = float32(bases.basis[k][start + a:start + b])
            x[a:b] += (m @ c).astype(np.float16)
        albedo[ih] = x[:3 * len(ih)].reshape(-1, 3)
        normal[ih] = x[3 * len(ih):].reshape(-1, 3)
    if feather > 0:
        albedo += feather_borders(bases, coeffs, feather).reshape(-1, 3)
    if albedo_lo is not None:
        albedo += residual_correction(bases, coeffs, albedo_lo, weight).reshape(-1, 3)
    rows, cols = bases.hi_fill()
    albedo = albedo.reshape(h, h, 3)[rows, cols]
    normal = normal.reshape(h, h, 3)[rows, cols]
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-6)
    return albedo, normal
