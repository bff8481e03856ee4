"""Quality measures that need no ground truth: how good a view's depth is, and how well a fit
explains its inputs.

Depth quality (``depth_quality``), per view, from the depth itself:

- noise: a plane is fitted by least squares to the valid depth in a (2r+1)^2 window (r about
  2 mm on the face) around every face pixel (moments by box filters, so no loop over pixels); the robust spread
  (1.4826 x median absolute residual at the window centre, corrected for the centre's own
  leverage in the fit) is the noise level: sensor noise, banding and ridges, plus what face
  curvature leaves over the window (~0.1 mm on the demo capture's crops).
- quantisation: raw disparity-coded depth (iPhone Portrait) takes few distinct values, so most
  steps between neighbouring pixels are exactly 0 and the rest are multiples of one step; the
  step is the lower mode of the non-zero steps when zero steps dominate (filtered depth shows
  no such histogram and reports 0).
  Filtered (smoothed) terraces keep no zero steps but their depth values still bunch at
  multiples of the step: the phase coherence |mean exp(2 pi i z / q)| of the face's depth
  values peaks there (``terrace_step``), beyond that of the depth smoothed over several
  terraces (the face's own shape coheres a little, at no particular step).
- sigma = sqrt(noise^2 + step^2 / 12): the per-sample standard deviation (reported; the
  refinement's prior grows with it). ``depth_weight`` turns noise, step and correlation into
  the view's MAP weight (Fisher information relative to the reference noise).
- correlation: the quantisation error is a function of the depth alone, one value across a
  terrace and along its iso-depth contour, so neighbouring pixels do not err independently:
  ``terrace_mm`` = step / median slope, and ``correlation_px`` (when a step is found) = the
  larger of the terrace width in pixels and the correlation area of the plane-fit residuals
  (sum of their autocorrelation coefficients over the 3 x 3 lags, ``correlation_area``; 1 for
  independent errors, 2.7-3.0 on the simulator's smoothed 1.1 mm terraces, where the error
  against the true depth measures 2.2-2.8). The depth likelihood counts 1 / correlation_px of
  a sample per pixel (effective sample count); the depth refinement, which samples the depth
  about every millimetre, counts terrace_mm / its sample spacing the same way.

Terraces smoothed after quantisation (``terrace_grid``, ``terrace_blur_px``): the grid's step
and offset from the phase coherence, and the blur that moved values off the grid (the depth
refinement forward-models both, ``fitting.terrace_blur``).

Fit quality (``landmark_error``, ``coefficient_stats``): inner-landmark reprojection error in
pixels and in % of the inter-ocular distance, and the size of the identity coefficients in
standard deviations.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

INNER_68 = np.arange(27, 68)      # nose, eyes, mouth of the Multi-PIE 68 (no jaw, no brows)
OUTER_EYE_CORNERS = (36, 45)


@dataclass
class DepthQuality:
    noise_mm: float          # robust spread of the residuals to local plane fits
    step_mm: float           # quantisation step found in the step histogram (0: none found)
    zero_step_fraction: float
    sigma_mm: float          # sqrt(noise^2 + step^2 / 12)
    pixels: int              # face pixels the estimate used
    correlation_px: float = 1.0   # pixels that share one quantisation error (terrace width; 1: independent)
    terrace_mm: float = 0.0       # terrace width on the face (step / median slope; pixels without a focal length)

    def to_dict(self) -> dict:
        return asdict(self)


def _box(x: np.ndarray, r: int) -> np.ndarray:
    return cv2.boxFilter(x, -1, (2 * r + 1, 2 * r + 1), normalize=False, borderType=cv2.BORDER_CONSTANT)


def plane_residuals(depth_mm: np.ndarray, valid: np.ndarray, radius: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Residual of each pixel to the least-squares plane z = a + b du + c dv over the valid
    pixels of its (2r+1)^2 window. depth_mm: (H, W); valid: (H, W) bool. Returns (residual (H, W),
    leverage-corrected ok mask (H, W): pixels whose window had enough valid neighbours)."""
    w = valid.astype(np.float64)
    z = np.where(valid, depth_mm, 0.0).astype(np.float64)
    H, W = z.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    # window moments about the window's centre pixel: sum over q of w (u_q - u_p)^i ... expand
    m = {}
    for name, f in (("1", w), ("u", w * u), ("v", w * v), ("uu", w * u * u), ("vv", w * v * v), ("uv", w * u * v),
                    ("z", w * z), ("uz", w * u * z), ("vz", w * v * z)):
        m[name] = _box(f, radius)
    n = m["1"]
    su, sv = m["u"] - n * u, m["v"] - n * v
    suu = m["uu"] - 2 * u * m["u"] + n * u * u
    svv = m["vv"] - 2 * v * m["v"] + n * v * v
    suv = m["uv"] - u * m["v"] - v * m["u"] + n * u * v
    suz = m["uz"] - u * m["z"]
    svz = m["vz"] - v * m["z"]
    A = np.stack([np.stack([n, su, sv], -1), np.stack([su, suu, suv], -1), np.stack([sv, suv, svv], -1)], -2)
    b = np.stack([m["z"], suz, svz], -1)
    ok = valid & (n >= 0.6 * (2 * radius + 1) ** 2)
    res = np.zeros_like(z)
    if ok.any():
        coef = np.linalg.solve(A[ok] + 1e-9 * np.eye(3), b[ok][..., None])[..., 0]
        # centre's leverage (e0^T A^-1 e0) shrinks its residual by (1 - h)
        h = np.linalg.inv(A[ok] + 1e-9 * np.eye(3))[:, 0, 0]
        res[ok] = (z[ok] - coef[:, 0]) / np.sqrt(np.clip(1.0 - h, 0.05, 1.0))
    return res, ok


def quantisation_step(depth_mm: np.ndarray, valid: np.ndarray, max_step_mm: float = 5.0) -> tuple[float, float]:
    """(step mm, fraction of exactly-zero steps) from the steps between valid neighbours
    (horizontal and vertical) below ``max_step_mm`` (edges left out)."""
    steps = []
    for axis in (0, 1):
        d = np.abs(np.diff(depth_mm, axis=axis))
        both = np.logical_and(np.take(valid, range(1, valid.shape[axis]), axis), np.take(valid, range(valid.shape[axis] - 1), axis))
        steps.append(d[both])
    s = np.concatenate(steps)
    s = s[s < max_step_mm]
    if len(s) < 100:
        return 0.0, 0.0
    zero = s < 1e-3
    f0 = float(zero.mean())
    if f0 < 0.3 or zero.all():
        return 0.0, f0
    nz = np.sort(s[~zero])
    # the lowest mode: the median of the non-zero steps below 1.5 x their 10th percentile
    low = nz[nz <= 1.5 * nz[int(0.1 * (len(nz) - 1))]]
    return float(np.median(low)), f0


def terrace_step(values_mm: np.ndarray, smooth_mm: np.ndarray | None = None, lo_mm: float = 0.3, hi_mm: float = 2.0,
                 sigmas: float = 5.0) -> float:
    """Quantisation step (mm) of depth values (M,) whose terraces were smoothed: on a 0.02 mm
    grid of q in [lo, hi], the largest q (q / k coheres too) whose phase coherence
    |mean exp(2 pi i z / q)| exceeds ``sigmas`` / sqrt(M) (random phases give ~ 0.9 / sqrt(M));
    0 when none does. A face's own shape coheres a little too (its broad, camera-facing parts
    put many pixels at a few depths: up to 0.035 at q ~ 1.8 mm on exact simulated depth, above
    5 / sqrt(M) once the noise is low, as after temporal fusion); ``smooth_mm`` (M,), the same
    pixels' values of the depth smoothed well beyond a terrace's width, keep that part and lose
    the terraces', so only the excess over their coherence counts (terraces: 0.10 excess, a
    face's shape <= 0.015)."""
    z = np.asarray(values_mm, np.float64)
    if len(z) < 500:
        return 0.0
    q = np.arange(lo_mm, hi_mm + 1e-9, 0.02)

    def coherence(x: np.ndarray, rows: int = 8) -> np.ndarray:
        # the phase in cycles, reduced to [0, 1) in float64, then float32 cos / sin (numpy's SIMD
        # loops): 5x faster than complex128 exp on (Q, M), the coherences within ~1e-8 of it;
        # ``rows`` periods at a time keep the (rows, M) temporaries in cache (2x faster, the
        # same values: each period's mean is its own row's)
        x = x - x.mean()
        out = np.empty(len(q))
        for i in range(0, len(q), rows):
            cyc = x[None] / q[i:i + rows, None]
            theta = (2 * np.pi * (cyc - np.floor(cyc))).astype(np.float32)
            out[i:i + rows] = np.hypot(np.cos(theta).mean(axis=1, dtype=np.float64),
                                       np.sin(theta).mean(axis=1, dtype=np.float64))
        return out

    R = coherence(z)
    if smooth_mm is not None:
        R = R - coherence(np.asarray(smooth_mm, np.float64))
    peak = R > sigmas / np.sqrt(len(z))
    return float(q[np.flatnonzero(peak)[-1]]) if peak.any() else 0.0


def smoothed(depth_mm: np.ndarray, valid: np.ndarray, sigma_px: float = 4.0) -> np.ndarray:
    """Gaussian-smoothed depth (H, W) over the valid pixels (normalised by their weight)."""
    w = cv2.GaussianBlur(valid.astype(np.float32), (0, 0), sigma_px)
    z = cv2.GaussianBlur(np.where(valid, depth_mm, 0).astype(np.float32), (0, 0), sigma_px)
    return z.astype(np.float64) / np.maximum(w, 1e-6)


def correlation_area(field: np.ndarray, mask: np.ndarray, radius: int = 1) -> float:
    """Sum of the autocorrelation coefficients of ``field`` (H, W) over ``mask`` at lags within
    ``radius`` (the centre counts 1): how many pixels' worth of one error a pixel's neighbourhood
    holds (1 for independent errors). By FFT, no loop over pixels."""
    H, W = field.shape
    e = np.where(mask, field - field[mask].mean(), 0.0)
    shape = (2 * H, 2 * W)
    F, M = np.fft.rfft2(e, shape), np.fft.rfft2(mask.astype(np.float64), shape)
    ac = np.fft.irfft2(F * np.conj(F), shape) / np.maximum(np.fft.irfft2(M * np.conj(M), shape), 1.0)
    if ac[0, 0] <= 0:
        return 1.0
    lags = np.arange(-radius, radius + 1)
    return float(ac[np.ix_(lags % shape[0], lags % shape[1])].sum() / ac[0, 0])


def depth_quality(depth_m: np.ndarray, mask: np.ndarray, focal_px: float | None = None,
                  window_mm: float = 2.0) -> DepthQuality:
    """Noise and quantisation of one view's depth (metres, 0 = none) over ``mask`` (H, W).
    The plane-fit window's radius is ``window_mm`` on the face (from ``focal_px`` and the
    median depth; 3 pixels without a focal length), so face curvature weighs the same at any
    resolution."""
    valid = (depth_m > 0) & np.isfinite(depth_m)
    zmm = np.where(valid, depth_m, 0.0) * 1e3
    radius, pixel_mm = 3, 1.0
    if focal_px and (valid & mask).any():
        pixel_mm = float(np.median(zmm[valid & mask])) / focal_px
        radius = int(np.clip(round(window_mm / pixel_mm), 1, 4))
    res, ok = plane_residuals(zmm, valid, radius)
    use = ok & mask
    if use.sum() < 50:
        return DepthQuality(float("nan"), 0.0, 0.0, float("nan"), int(use.sum()))
    r = res[use]
    r = r[np.abs(r) < 10.0]                      # edges and flying pixels are not noise
    noise = float(1.4826 * np.median(np.abs(r - np.median(r))))
    step, f0 = quantisation_step(zmm, valid & mask)
    if step == 0.0:
        step = terrace_step(zmm[use], smoothed(zmm, valid)[use])
    terrace = 0.0
    if step > 0:
        gy, gx = np.gradient(np.where(valid, zmm, np.nan))
        g = np.hypot(gx, gy)[use]                     # mm per pixel
        g = g[np.isfinite(g) & (g < 10.0)]
        if len(g):
            terrace = step / max(float(np.median(g)), 1e-6) * (pixel_mm if focal_px else 1.0)
    corr = max(1.0, terrace / pixel_mm) if focal_px else max(1.0, terrace)
    if step > 0:
        corr = max(corr, correlation_area(res, use & (np.abs(res) < 10.0)))
    return DepthQuality(noise, step, f0, float(np.hypot(noise, step / np.sqrt(12.0))), int(use.sum()), float(corr),
                        float(terrace))


def depth_weight(q: DepthQuality, reference_mm: float) -> float:
    """MAP scale of one view's depth term: its Fisher information per pixel relative to a view of
    the reference noise (the one the weights were tuned on), N_eff / sigma^2 against N / reference^2.

    The per-pixel error is the reference's (model misfit and the noise the weights were tuned
    with) plus what this view adds: white noise beyond the reference, and the quantisation error
    step^2 / 12, which one error shares over ``correlation_px`` pixels (its effective sample count
    is N / correlation_px, so it counts correlation_px times):
        w = reference^2 / (reference^2 + max(0, noise^2 - reference^2) + correlation_px step^2 / 12).
    Clean depth (noise <= reference, no step) keeps w = 1. The same for the l1 and l2 losses: the
    loss shape decides how outliers pull, the weight how much the view's depth knows."""
    if not np.isfinite(q.noise_mm) or q.noise_mm < 0:
        return 1.0
    r2 = reference_mm ** 2
    excess = max(0.0, q.noise_mm ** 2 - r2) + max(1.0, q.correlation_px) * q.step_mm ** 2 / 12.0
    return float(r2 / (r2 + excess))


def landmark_error(projected: np.ndarray, detected: np.ndarray, use: np.ndarray, px_scale: np.ndarray) -> dict:
    """Reprojection error of the inner 68 landmarks over all views.

    projected, detected: (B, 68, 2) crop pixels (NaN missing); use: (B, 68) bool; px_scale: (B,)
    original pixels per crop pixel. Returns mean px (original image), mean % of each view's
    inter-ocular distance (outer eye corners), and per-view values."""
    inner = np.zeros(projected.shape[1], bool)
    inner[INNER_68] = True
    ok = use & inner[None] & np.isfinite(detected).all(-1) & np.isfinite(projected).all(-1)
    e = np.linalg.norm(np.nan_to_num(projected - detected), axis=-1)           # (B, 68) crop px
    a, b = OUTER_EYE_CORNERS
    iod = np.linalg.norm(detected[:, a] - detected[:, b], axis=-1)             # (B,) crop px
    per_view = []
    for i in range(len(e)):
        if ok[i].any() and np.isfinite(iod[i]) and iod[i] > 0:
            per_view.append({"px": float(e[i][ok[i]].mean() * px_scale[i]), "iod_pct": float(100 * e[i][ok[i]].mean() / iod[i]),
                             "points": int(ok[i].sum())})
        else:
            per_view.append({"px": None, "iod_pct": None, "points": 0})
    good = [p for p in per_view if p["px"] is not None]
    n = sum(p["points"] for p in good)
    if not n:
        return {"px": None, "iod_pct": None, "per_view": per_view}
    return {"px": sum(p["px"] * p["points"] for p in good) / n,
            "iod_pct": sum(p["iod_pct"] * p["points"] for p in good) / n, "per_view": per_view}


def coefficient_stats(c: np.ndarray, limit_sd: float = 3.0) -> dict:
    """Size of coefficients (K,) in standard deviations: norm, rms, max |c|, how many beyond ``limit_sd``."""
    c = np.asarray(c, np.float64)
    if not len(c):
        return {"norm_sd": 0.0, "rms_sd": 0.0, "max_abs_sd": 0.0, "beyond_limit": 0, "limit_sd": limit_sd}
    return {"norm_sd": float(np.linalg.norm(c)), "rms_sd": float(np.sqrt(np.mean(c * c))),
            "max_abs_sd": float(np.abs(c).max()), "beyond_limit": int((np.abs(c) > limit_sd).sum()), "limit_sd": limit_sd}


def normalized_blur(z: np.ndarray, valid: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian blur of ``z`` (H, W) over its ``valid`` pixels only (normalised convolution: a
    phone's or select-frames' depth filter gives invalid pixels no weight); (H, W), 0 outside."""
    if sigma_px <= 0:
        return np.where(valid, z, 0.0)
    w = cv2.GaussianBlur(valid.astype(np.float64), (0, 0), sigma_px)
    out = cv2.GaussianBlur(np.where(valid, z, 0.0).astype(np.float64), (0, 0), sigma_px) / np.maximum(w, 1e-9)
    return np.where(valid, out, 0.0)


def _coherence(z: np.ndarray, q: float) -> complex:
    return complex(np.exp(2j * np.pi * z / q).mean())


def terrace_grid(values_mm: np.ndarray, step_mm: float, spread: float = 0.05) -> tuple[float, float]:
    """(step, offset) mm of the quantisation grid offset + k step of depth values (M,): the
    step refined to the phase coherence's peak within ``spread`` of ``step_mm`` (the coherence
    falls off fast with a step a few % off: the phase drifts over the face's depth range), the
    offset its phase."""
    grid = step_mm * np.linspace(1 - spread, 1 + spread, 101)
    q = float(grid[np.argmax([abs(_coherence(values_mm, g)) for g in grid])])
    return q, float(q * np.angle(_coherence(values_mm, q)) / (2 * np.pi))


def quantise(z: np.ndarray, step: float, offset: float) -> np.ndarray:
    """Values (any shape) rounded to the grid offset + k step."""
    return offset + step * np.round((z - offset) / step)


def terrace_blur_px(depth_mm: np.ndarray, valid: np.ndarray, use: np.ndarray, step_mm: float, offset_mm: float,
                    max_px: float = 3.0) -> float:
    """Gaussian sigma (pixels) by which terraces on the grid ``offset_mm + k step_mm``
    (``terrace_grid``) were smoothed after quantisation.

    Raw terraces put every value on the grid (phase coherence |mean exp(2 pi i z / q)| = 1); the
    blur moves the values near each riser off it, the more the wider the blur is against the
    terraces. The face's own terrace widths are kept by a smooth stand-in of its surface (the
    depth blurred by one median terrace width, which leaves no ripple), re-quantised on the
    grid and blurred by candidate sigmas; the sigma whose coherence matches the measured one is
    the estimate (linear between a 0.125 px grid; 0 when the terraces are raw, ``max_px`` at
    most). depth_mm, valid, use: (H, W); ``use`` the face pixels."""
    use = use & valid
    if step_mm <= 0 or use.sum() < 500:
        return 0.0
    z = np.where(valid, depth_mm, 0.0).astype(np.float64)
    gy, gx = np.gradient(np.where(valid, z, np.nan))
    g = np.hypot(gx, gy)[use]
    g = g[np.isfinite(g) & (g < 10.0 * step_mm)]
    width = step_mm / max(float(np.median(g)), 1e-6) if len(g) else 3.0
    raw = quantise(normalized_blur(z, valid, float(np.clip(width, 2.0, 12.0))), step_mm, offset_mm)
    sig = np.arange(0.0, max_px + 1e-9, 0.125)
    pred = np.array([abs(_coherence(normalized_blur(raw, valid, s)[use], step_mm)) for s in sig])
    m = abs(_coherence(z[use], step_mm))
    below = np.flatnonzero(pred <= m)
    if not len(below) or below[0] == 0:
        return float(max_px) if not len(below) else 0.0
    i = below[0]
    t = (pred[i - 1] - m) / max(pred[i - 1] - pred[i], 1e-12)
    return float(sig[i - 1] + t * (sig[i] - sig[i - 1]))
