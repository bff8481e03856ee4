"""Scalp hair for the simulator: strands grown from the scalp, rendered as thin ribbons.

This generator is deliberately unrelated to the hair library (``hifihead.hair``): the library
wraps layered shells around the scalp by casting rays from the head centre, while here every
hair strand is grown from a root sampled on the skin, bent by gravity and a comb direction,
kept off the skin by a nearest-vertex push, and drawn as a ribbon of triangles. Estimation
measured on these renders is therefore not measured against its own model.

Styles carry the library's names so that the truth label can be compared with the chosen
style; ``LENGTH_CLASS`` groups them by where the hair ends (above the ears, at the chin, at
the shoulders). Colour follows a two-pigment melanin absorption model (eumelanin and
pheomelanin absorption spectra at R, G, B, as in d'Eon et al. 2011).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import vertex_normals

STYLES = ("bald", "buzz", "short", "side_part", "fringe", "receding", "medium", "bob_volume",
          "long_straight", "long_wavy", "ponytail", "bun", "afro")
LENGTH_CLASS = {"bald": "bald", "buzz": "above_ears", "short": "above_ears", "side_part": "above_ears",
                "fringe": "above_ears", "receding": "above_ears", "bun": "above_ears",
                "medium": "to_chin", "bob_volume": "to_chin", "afro": "to_chin",
                "long_straight": "to_shoulders", "long_wavy": "to_shoulders", "ponytail": "to_shoulders"}

# absorption per unit concentration at (R, G, B) (d'Eon et al. 2011, "An energy-conserving hair
# reflectance model")
EUMELANIN = np.array([0.419, 0.697, 1.37])
PHEOMELANIN = np.array([0.187, 0.4, 1.05])


def melanin_colour(eumelanin: float, pheomelanin: float) -> np.ndarray:
    """Linear RGB albedo (3,) of a fibre with these pigment concentrations."""
    return 0.85 * np.exp(-(eumelanin * EUMELANIN + pheomelanin * PHEOMELANIN))


@dataclass
class SimHair:
    """Ribbon mesh of the hair in head-model coordinates: vertices (V, 3) m, triangles (T, 3),
    per-vertex linear colours (V, 3) and shading normals (V, 3); the truth label."""

    vertices: np.ndarray
    triangles: np.ndarray
    colors: np.ndarray
    normals: np.ndarray
    style: str
    colour_linear: np.ndarray
    eumelanin: float
    pheomelanin: float

    def truth(self) -> dict:
        return {"style": self.style, "length_class": LENGTH_CLASS[self.style],
                "colour_linear": [round(float(c), 5) for c in self.colour_linear],
                "eumelanin": round(self.eumelanin, 4), "pheomelanin": round(self.pheomelanin, 4),
                "n_triangles": int(len(self.triangles))}


@dataclass(frozen=True)
class _Growth:
    length: float            # m, mean strand length
    n_strands: int
    segments: int
    lift: float              # 0 = combed flat onto the scalp, 1 = straight out
    gravity: float           # pull down per segment (relative to the segment)
    curl: float              # random turn per segment
    width: float             # ribbon width at the root, m
    comb: str                # back, part, forward, up, tie


_GROWTH = {
    "buzz": _Growth(0.006, 9000, 2, 0.05, 0.0, 0.0, 0.004, "back"),
    "short": _Growth(0.045, 6000, 5, 0.25, 0.25, 0.05, 0.005, "back"),
    "receding": _Growth(0.04, 5000, 5, 0.25, 0.25, 0.05, 0.005, "back"),
    "side_part": _Growth(0.07, 6000, 6, 0.2, 0.3, 0.04, 0.005, "part"),
    "fringe": _Growth(0.08, 6000, 6, 0.15, 0.35, 0.04, 0.005, "forward"),
    "medium": _Growth(0.16, 9000, 9, 0.15, 0.5, 0.04, 0.006, "back"),
    "bob_volume": _Growth(0.15, 9000, 9, 0.45, 0.35, 0.08, 0.006, "back"),
    "long_straight": _Growth(0.32, 9000, 13, 0.1, 0.6, 0.02, 0.006, "back"),
    "long_wavy": _Growth(0.30, 9000, 13, 0.3, 0.5, 0.25, 0.006, "back"),
    "ponytail": _Growth(0.0, 5000, 6, 0.02, 0.0, 0.0, 0.005, "tie"),
    "bun": _Growth(0.0, 5000, 6, 0.02, 0.0, 0.0, 0.005, "tie"),
    "afro": _Growth(0.075, 7000, 6, 0.85, 0.05, 0.45, 0.007, "up"),
}


def _frame(vertices: np.ndarray, landmarks68: np.ndarray) -> tuple[np.ndarray, float]:
    """Head centre (3,) (mid-skull at brow height) and the brow height."""
    brow_y = float(landmarks68[17:27, 1].mean())
    band = vertices[np.abs(vertices[:, 1] - brow_y) < 0.02]
    c = np.array([landmarks68[:, 0].mean(), brow_y, 0.5 * (band[:, 2].min() + band[:, 2].max())])
    return c, brow_y


def _hairline(az_deg: np.ndarray, style: str, rng: np.random.Generator) -> np.ndarray:
    """Height above the brow line (m) where hair starts, by azimuth |phi| (0 = front)."""
    knots = np.array([0, 35, 60, 85, 105, 130, 180])
    front = rng.uniform(0.05, 0.065)
    heights = np.array([front, 0.92 * front, 0.035, 0.015, 0.004, -0.07, -0.085])
    if style == "receding":
        heights[:3] += np.array([rng.uniform(0.025, 0.04), 0.045, 0.03])
    return np.interp(np.abs(az_deg), knots, heights)


def _sample_roots(vertices, triangles, centre, brow_y, style, n, rng):
    """n roots (n, 3) on the skin inside the hair region, with outward normals (n, 3)."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    mid = (a + b + c) / 3
    rel = mid - centre
    az = np.degrees(np.arctan2(rel[:, 0], rel[:, 2]))
    inside = (mid[:, 1] - brow_y) > _hairline(az, style, rng)
    inside &= np.linalg.norm(rel, axis=1) > 0.06           # skin, not the inner mouth or eye sockets
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1) * inside
    pick = rng.choice(len(triangles), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    p = (1 - s)[:, None] * a[pick] + (s * (1 - r2))[:, None] * b[pick] + (s * r2)[:, None] * c[pick]
    nrm = np.cross(b[pick] - a[pick], c[pick] - a[pick])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    radial = p - centre
    nrm *= np.sign((nrm * radial).sum(1, keepdims=True) + 1e-12)
    return p, nrm


def _tangent(v: np.ndarray, n: np.ndarray) -> np.ndarray:
    t = v - (v * n).sum(1, keepdims=True) * n
    return t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)


def _comb(kind: str, roots: np.ndarray, normals: np.ndarray, centre: np.ndarray, target: np.ndarray | None,
          rng: np.random.Generator) -> np.ndarray:
    """Unit tangent direction (n, 3) the hair is combed in at each root."""
    rel = roots - centre
    if kind == "back":
        v = np.array([0.0, -0.6, -1.0]) + 0.8 * np.stack([np.sign(rel[:, 0]), np.zeros(len(rel)), np.zeros(len(rel))], 1)
    elif kind == "part":
        part_x = centre[0] + rng.choice([-1, 1]) * 0.03
        v = np.stack([np.sign(roots[:, 0] - part_x), -0.4 * np.ones(len(rel)), -0.3 * np.ones(len(rel))], 1)
    elif kind == "forward":
        front = rel[:, 2] > 0.0
        v = np.where(front[:, None], np.array([0.0, -1.0, 0.6]), np.array([0.0, -0.6, -1.0]))
        v = v + 0.5 * np.stack([np.sign(rel[:, 0]), np.zeros(len(rel)), np.zeros(len(rel))], 1)
    elif kind == "up":
        v = rel
    else:  # "tie": towards the tie point
        v = target[None, :] - roots
    return _tangent(v + 0.15 * rng.normal(size=v.shape), normals)


class _Skin:
    """Nearest-vertex push that keeps strand points ``clearance`` outside the skin."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray):
        self.vertices = vertices
        self.normals = vertex_normals(vertices, triangles)
        self.tree = cKDTree(vertices)

    def push(self, p: np.ndarray, clearance: float) -> np.ndarray:
        _, idx = self.tree.query(p)
        n = self.normals[idx]
        s = ((p - self.vertices[idx]) * n).sum(1)
        return p + np.maximum(clearance - s, 0)[:, None] * n

    def snap(self, p: np.ndarray, clearance: float) -> np.ndarray:
        """Points moved along the skin normal to exactly ``clearance`` off the skin."""
        _, idx = self.tree.query(p)
        n = self.normals[idx]
        s = ((p - self.vertices[idx]) * n).sum(1)
        return p + (clearance - s)[:, None] * n

    def normal_at(self, p: np.ndarray) -> np.ndarray:
        return self.normals[self.tree.query(p)[1]]


def _grow(roots, normals, comb, g: _Growth, skin: _Skin, rng, skull_y: float,
          target: np.ndarray | None = None) -> np.ndarray:
    """Strand polylines (S, K+1, 3) from roots (S, 3). Over the skull (above ``skull_y``) a
    combed strand hugs the skin; below it hangs free. With a ``target`` (a tie) every strand
    runs over the scalp to it and stops there."""
    n = len(roots)
    if target is None:
        length = g.length * rng.uniform(0.8, 1.2, n)
    else:
        length = 1.6 * np.linalg.norm(target - roots, axis=1)
    seg = (length / g.segments)[:, None]
    d = g.lift * normals + (1 - g.lift) * comb
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = [roots + 0.0005 * normals]
    for k in range(g.segments):
        prev = pts[-1]
        step = seg
        if target is not None:
            to = target - prev
            step = np.minimum(seg, np.linalg.norm(to, axis=1, keepdims=True))
            d = _tangent(to, skin.normal_at(prev))
        p = prev + step * d
        clearance = 0.002 + 0.0006 * k
        p = skin.push(p, clearance)
        if g.lift < 0.5:  # combed hair lies on the skull
            hug = (p[:, 1] > skull_y) | (target is not None)
            p[hug] = skin.snap(p[hug], clearance)
        step_v = p - prev
        d = step_v / np.maximum(np.linalg.norm(step_v, axis=1, keepdims=True), 1e-9)
        d = d + g.gravity * np.array([0.0, -1.0, 0.0]) + g.curl * rng.normal(size=d.shape)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        pts.append(p)
    return np.stack(pts, axis=1)


def _ribbons(strands: np.ndarray, centre: np.ndarray, width: float, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ribbon vertices (S*(K+1)*2, 3), triangles and shading normals of strands (S, K+1, 3)."""
    s, k1, _ = strands.shape
    tang = np.gradient(strands, axis=1)
    tang /= np.maximum(np.linalg.norm(tang, axis=-1, keepdims=True), 1e-12)
    radial = strands - centre
    radial /= np.maximum(np.linalg.norm(radial, axis=-1, keepdims=True), 1e-12)
    side = np.cross(tang, radial)
    side /= np.maximum(np.linalg.norm(side, axis=-1, keepdims=True), 1e-12)
    taper = np.linspace(1.0, 0.4, k1)[None, :, None] * width * rng.uniform(0.7, 1.3, (s, 1, 1))
    verts = np.stack([strands - 0.5 * taper * side, strands + 0.5 * taper * side], axis=2)   # (S, K1, 2, 3)
    normal = np.cross(side, tang)
    normal *= np.sign((normal * radial).sum(-1, keepdims=True) + 1e-12)
    normal = 0.5 * normal + 0.5 * radial
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    base = (np.arange(s)[:, None] * k1 + np.arange(k1 - 1)[None, :]) * 2            # (S, K)
    quad = np.stack([base, base + 1, base + 2, base + 3], axis=-1).reshape(-1, 4)
    tris = np.concatenate([quad[:, [0, 1, 2]], quad[:, [1, 3, 2]]])
    return verts.reshape(-1, 3), tris, np.repeat(normal, 2, axis=1).reshape(-1, 3)


def _bundle(start: np.ndarray, n: int, length: float, segments: int, spread: float, rng) -> np.ndarray:
    """A hanging tail: strands (n, K+1, 3) from around ``start`` falling down and slightly back."""
    off = rng.normal(size=(n, 3)) * spread
    t = np.linspace(0, 1, segments + 1)[None, :, None]
    fall = np.array([0.0, -1.0, -0.25]) * length * rng.uniform(0.85, 1.1, (n, 1, 1)) * t
    widen = off[:, None, :] * (1 + 1.5 * t)
    return start + widen + fall


def _ball(centre: np.ndarray, radius: float, n: int, segments: int, rng) -> np.ndarray:
    """Strands (n, K+1, 3) wound on a sphere (a bun): arcs of random great circles."""
    a = rng.normal(size=(n, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = _tangent(rng.normal(size=(n, 3)), a)
    ang = rng.uniform(0, 2 * np.pi, (n, 1)) + np.linspace(0, 1.2, segments + 1)[None, :]
    r = radius * rng.uniform(0.9, 1.05, (n, 1, 1))
    return centre + r * (np.cos(ang)[..., None] * a[:, None] + np.sin(ang)[..., None] * b[:, None])


def grow_hair(vertices: np.ndarray, triangles: np.ndarray, landmarks68: np.ndarray, style: str,
              rng: np.random.Generator, eumelanin: float | None = None, pheomelanin: float | None = None) -> SimHair | None:
    """Hair of ``style`` on a head (vertices (N, 3) m, triangles (F, 3), landmarks68 (68, 3));
    None for bald. Pigment concentrations are drawn when not given."""
    if style not in STYLES:
        raise ValueError(f"unknown hair style {style!r} (choose from {', '.join(STYLES)})")
    if style == "bald":
        return None
    eu = float(eumelanin if eumelanin is not None else np.exp(rng.uniform(np.log(0.15), np.log(9.0))))
    ph = float(pheomelanin if pheomelanin is not None else eu * rng.uniform(0.05, 0.6) + rng.uniform(0, 0.4))
    g = _GROWTH[style]
    centre, brow_y = _frame(vertices, landmarks68)
    skin = _Skin(vertices, triangles)
    roots, normals = _sample_roots(vertices, triangles, centre, brow_y, style, g.n_strands, rng)
    target = None
    if style == "ponytail":
        target = centre + np.array([0.0, 0.02, -0.115])
    elif style == "bun":
        target = centre + np.array([0.0, 0.085, -0.085])
    comb = _comb(g.comb, roots, normals, centre, target, rng)
    skull_y = brow_y - 0.01
    if target is not None:
        strands = _grow(roots, normals, comb, g, skin, rng, skull_y, target)
        extra = (_bundle(target, 1500, 0.22, 10, 0.012, rng) if style == "ponytail"
                 else _ball(target + np.array([0.0, 0.015, -0.02]), 0.035, 1800, 8, rng))
        parts = [(strands, g.width), (extra, 0.006)]
    else:
        parts = [(_grow(roots, normals, comb, g, skin, rng, skull_y), g.width)]
    verts, tris, nrms, cols = [], [], [], []
    colour = melanin_colour(eu, ph)
    offset = 0
    for strands, width in parts:
        v, t, nr = _ribbons(strands, centre, width, rng)
        jitter = np.exp(rng.normal(0, 0.08, (len(strands), 1)))                          # per strand
        col = np.repeat(np.clip(colour[None] * jitter / np.exp(0.08 ** 2 / 2), 0, 1), v.shape[0] // len(strands), axis=0)
        verts.append(v); tris.append(t + offset); nrms.append(nr); cols.append(col)
        offset += len(v)
    return SimHair(vertices=np.concatenate(verts), triangles=np.concatenate(tris).astype(np.int64),
                   colors=np.concatenate(cols).astype(np.float32), normals=np.concatenate(nrms).astype(np.float32),
                   style=style, colour_linear=colour, eumelanin=eu, pheomelanin=ph)
