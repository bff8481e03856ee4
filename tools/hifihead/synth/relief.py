"""Fine skin relief as a height map (R, R) in millimetres over the face UV tile.

Pores are dimples at random texels (density per mm^2 of skin, so the texel size does not
change how many there are), wrinkles are grooves whose paths are functions of the baked mean
position (forehead lines follow x, crow's feet radiate from the outer eye corner), and a
band-limited noise gives the skin's micro-texture. Negative height = into the skin.
"""

from __future__ import annotations

import cv2
import numpy as np

from . import anatomy
from .face_uv import FaceUV


def smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cell_px: float) -> np.ndarray:
    """Zero-mean, unit-variance noise (H, W) float32 with features about ``cell_px`` wide:
    a coarse random grid upsampled bicubically."""
    h, w = shape
    gh, gw = max(2, int(np.ceil(h / cell_px)) + 3), max(2, int(np.ceil(w / cell_px)) + 3)
    grid = rng.standard_normal((gh, gw)).astype(np.float32)
    up = cv2.resize(grid, (int(round(gw * cell_px)), int(round(gh * cell_px))), interpolation=cv2.INTER_CUBIC)
    y0, x0 = int(cell_px), int(cell_px)
    out = up[y0:y0 + h, x0:x0 + w]
    out = out - out.mean()
    return (out / max(float(out.std()), 1e-6)).astype(np.float32)


def fractal_noise(rng: np.random.Generator, shape: tuple[int, int], cell_px: float,
                  octaves: int = 3, gain: float = 0.5) -> np.ndarray:
    """Sum of ``octaves`` smooth noises, each half the size and ``gain`` the amplitude of the
    last, renormalised to unit variance."""
    total = np.zeros(shape, np.float32)
    for k in range(octaves):
        total += (gain ** k) * smooth_noise(rng, shape, max(cell_px / 2 ** k, 1.5))
    return total / np.float32(np.sqrt(sum(gain ** (2 * k) for k in range(octaves))))


def random_dots(rng: np.random.Generator, density: np.ndarray, sigma_px: float) -> np.ndarray:
    """Dots at random texels, ``density`` (H, W) expected dots per texel, each a Gaussian of
    ``sigma_px`` with a random peak in (0.4, 1]: (H, W) float32.

    Dots smaller than a texel keep their area, not their peak: at a coarse resolution a
    pore covers part of a texel and darkens it by that much, not all of it."""
    u = rng.random(density.shape, dtype=np.float32)
    hit = u < density
    imp = np.where(hit, 1.0 - 0.6 * u / np.maximum(density, 1e-12), 0.0).astype(np.float32)
    blur = max(sigma_px, 0.6)
    out = cv2.GaussianBlur(imp, (0, 0), blur) * np.float32(2 * np.pi * blur ** 2)
    return out * np.float32(min(1.0, (sigma_px / blur) ** 2))


def pores(space: FaceUV, rng: np.random.Generator, density_per_mm2: np.ndarray) -> np.ndarray:
    """Pore dimples (R, R) in 0..1 (1 at the centre of the deepest pore): scale by -depth.

    density_per_mm2: expected pores per mm^2 of skin (R, R); a quarter of them coarse."""
    d = density_per_mm2 * space.area_mm2
    ppm = space.px_per_mm
    fine = random_dots(rng, 0.75 * d, 0.07 * ppm)
    coarse = random_dots(rng, 0.25 * d, 0.13 * ppm)
    return np.clip(0.7 * fine + coarse, 0, 1)


def pore_density(space: FaceUV, lip_weight: np.ndarray) -> np.ndarray:
    """Typical pores per mm^2 (R, R): most on the nose and cheeks, few on eyelids, none on lips."""
    lm = space.landmarks_mm
    base = np.full(space.inside.shape, 0.9, np.float32)
    base += 1.6 * space.regions["nose"]
    for side in (anatomy.RIGHT, anatomy.LEFT):
        base += 0.8 * anatomy.blob(space, anatomy.cheek_centre(space, side), 18.0)
    base += 0.5 * anatomy.blob(space, anatomy.on_skin(space, lm[8] + np.array([0, 10.0, 0])), 12.0)
    base *= 1 - 0.7 * anatomy.eyelids(space)
    return base * (1 - np.clip(lip_weight * 1.5, 0, 1))


def groove(distance_mm: np.ndarray, width_mm: float) -> np.ndarray:
    """Wrinkle cross-section: 1 at the crease, Gaussian-shaped falloff of ``width_mm`` sigma."""
    return np.exp(-0.5 * (distance_mm / width_mm) ** 2).astype(np.float32)


def _crop(space: FaceUV, centre_mm, radius_mm: float):
    """(window, positions (h, w, 3) mm) of the texels near a point."""
    win = space.window(np.asarray(centre_mm, np.float64), radius_mm)
    return win, space.position[win]


def forehead_lines(space: FaceUV, rng: np.random.Generator, age: float, region: np.ndarray) -> np.ndarray:
    """Horizontal forehead creases (R, R) in 0..1, inside ``region`` (anatomy.forehead)."""
    lm = space.landmarks_mm
    brow_top = float(lm[17:27, 1].max())
    half_width = abs(lm[17, 0])
    out = np.zeros(space.inside.shape, np.float32)
    win, p = _crop(space, [0.0, brow_top + 30.0, lm[27, 2]], 80.0)
    x, y = p[..., 0], p[..., 1]
    local = np.zeros(x.shape, np.float32)
    n = int(rng.integers(2, 4 + int(round(3 * age))))
    spacing = rng.uniform(6.0, 10.0)
    start = brow_top + rng.uniform(8.0, 14.0)
    for k in range(n):
        wavelength, phase = rng.uniform(30.0, 80.0), rng.uniform(0, 2 * np.pi)
        amplitude, bend = rng.uniform(0.5, 2.5), rng.uniform(-0.002, 0.004)
        centre = start + k * spacing + rng.normal(0, 1.0)
        path = centre + amplitude * np.sin(2 * np.pi * x / wavelength + phase) + bend * x * x
        # each line spans part of the forehead, fading at its ends
        x0, x1 = -rng.uniform(10.0, half_width + 5.0), rng.uniform(10.0, half_width + 5.0)
        span = anatomy.smoothstep(x0 - 8, x0 + 4, x) * anatomy.smoothstep(x1 + 8, x1 - 4, x)
        strength = rng.uniform(0.4, 1.0) * (1.0 - 0.12 * k)
        local = np.maximum(local, strength * span * groove(y - path, rng.uniform(0.25, 0.5)))
    out[win] = local * region[win]
    return out


def crows_feet(space: FaceUV, rng: np.random.Generator, age: float) -> np.ndarray:
    """Lines radiating from the outer eye corners (R, R) in 0..1."""
    lm = space.landmarks_mm
    out = np.zeros(space.inside.shape, np.float32)
    n = int(rng.integers(2, 4 + int(round(3 * age))))
    angles = np.sort(rng.uniform(-40, 45, n))
    lengths = rng.uniform(6.0, 10.0 + 10.0 * age, n)
    strengths = rng.uniform(0.4, 1.0, n)
    widths = rng.uniform(0.25, 0.45, n)
    for side, sign in ((anatomy.RIGHT, -1.0), (anatomy.LEFT, 1.0)):
        c = lm[anatomy.OUTER_CANTHUS[side]]
        win, p = _crop(space, c, 24.0)
        dx, dy, dz = p[..., 0] - c[0], p[..., 1] - c[1], p[..., 2] - c[2]
        # lateral distance measured around the temple (in the x-z plane), signed outwards
        a = np.sqrt(dx * dx + dz * dz) * np.where(sign * dx > 0, 1.0, -1.0).astype(np.float32)
        r = np.sqrt(a * a + dy * dy)
        theta = np.arctan2(dy, a)
        lateral = anatomy.smoothstep(0.0, 3.0, a)
        local = np.zeros(a.shape, np.float32)
        for ang, length, strength, width in zip(angles + rng.normal(0, 5, n), lengths * np.exp(rng.normal(0, 0.15, n)),
                                                strengths, widths):
            across = r * np.sin(theta - np.float32(np.radians(ang)))
            along = anatomy.smoothstep(3.0, 6.0, r) * anatomy.smoothstep(length, length * 0.6, r)
            local = np.maximum(local, strength * along * groove(across, width))
        out[win] = local * lateral
    return out


def glabella_lines(space: FaceUV, rng: np.random.Generator) -> np.ndarray:
    """Vertical frown lines between the brows (R, R) in 0..1."""
    lm = space.landmarks_mm
    y0, y1 = lm[27, 1] - 2.0, float(lm[17:27, 1].max()) + 6.0
    out = np.zeros(space.inside.shape, np.float32)
    win, p = _crop(space, [0.0, 0.5 * (y0 + y1), lm[27, 2]], 30.0)
    local = np.zeros(p.shape[:2], np.float32)
    along = anatomy.smoothstep(y0 - 3, y0 + 3, p[..., 1]) * anatomy.smoothstep(y1 + 3, y1 - 3, p[..., 1])
    front = anatomy.smoothstep(lm[27, 2] - 20, lm[27, 2] - 8, p[..., 2])
    for sign in (-1.0, 1.0):
        x_line = sign * rng.uniform(4.0, 9.0) + rng.normal(0, 0.5) * (p[..., 1] - y0) / 10.0
        local = np.maximum(local, rng.uniform(0.4, 1.0) * groove(p[..., 0] - x_line, rng.uniform(0.5, 0.9)))
    out[win] = local * along * front
    return out


def nasolabial_folds(space: FaceUV, rng: np.random.Generator) -> np.ndarray:
    """Broad folds from the nose wings past the mouth corners (R, R) in 0..1."""
    lm = space.landmarks_mm
    out = np.zeros(space.inside.shape, np.float32)
    for side, sign in ((anatomy.RIGHT, -1.0), (anatomy.LEFT, 1.0)):
        corner = lm[anatomy.MOUTH_CORNER[side]]
        a = lm[anatomy.NOSE_WING[side], :2] + np.array([sign * 4.0, 2.0])
        b = corner[:2] + np.array([sign * rng.uniform(5, 9), -rng.uniform(5, 12)])
        win, p = _crop(space, [*(0.5 * (a + b)), corner[2]], 0.5 * np.linalg.norm(b - a) + 15.0)
        q = p[..., :2]
        ab = (b - a).astype(np.float32)
        t = np.clip(((q - a.astype(np.float32)) @ ab) / (ab @ ab), 0, 1)
        d = np.linalg.norm(q - (a.astype(np.float32) + t[..., None] * ab), axis=-1)
        taper = anatomy.smoothstep(0.0, 0.15, t) * anatomy.smoothstep(1.0, 0.7, t)
        front = anatomy.smoothstep(corner[2] - 25, corner[2] - 10, p[..., 2])
        out[win] = np.maximum(out[win], taper * front * groove(d, rng.uniform(1.0, 1.8)))
    return out


def lip_lines(space: FaceUV, rng: np.random.Generator, lip_weight: np.ndarray) -> np.ndarray:
    """Near-vertical fine furrows across the lips (R, R) in 0..1, irregular and broken."""
    lm = space.landmarks_mm
    out = np.zeros(space.inside.shape, np.float32)
    win, p = _crop(space, lm[anatomy.OUTER_LIP].mean(axis=0), 40.0)
    if p.size == 0:
        return out
    ppm = space.px_per_mm
    period = rng.uniform(0.8, 1.4)
    # furrows fan out from the mouth centre (bend x with height) and wander
    yc = lm[[62, 66], 1].mean()
    fan = p[..., 0] * (1 + 0.02 * np.abs(p[..., 1] - yc))
    wander = 0.6 * period * smooth_noise(rng, fan.shape, 3 * ppm)
    lines = np.maximum(np.cos(np.float32(2 * np.pi / period) * (fan + wander)), 0) ** 3
    broken = anatomy.smoothstep(-0.8, 0.8, smooth_noise(rng, fan.shape, 2 * ppm))
    out[win] = lines * broken * anatomy.smoothstep(0.3, 0.9, lip_weight[win])
    return out


def micro_relief(space: FaceUV, rng: np.random.Generator) -> np.ndarray:
    """Unit-variance band-pass noise (R, R) at 0.3-1 mm: the skin's fine grain."""
    ppm = space.px_per_mm
    a = smooth_noise(rng, space.inside.shape, max(0.35 * ppm, 1.5))
    b = smooth_noise(rng, space.inside.shape, max(1.0 * ppm, 2.0))
    return (0.7 * a + 0.5 * b).astype(np.float32)
