"""Deterministic augmented face shapes from a set of aligned sources (paper, "Data Generation
and Perturbation").

Generated model ``i`` depends only on (seed, i): pair ``j = i // 2`` takes receiver source
``j % S``, replaces its nose (pitch-perturbed, +-1 deg), mouth (likewise) and eyes (no
perturbation) with those of random other sources, then applies a rigid perturbation (+-1 deg
yaw/pitch/roll, +-1 % translation per axis of the face's extent, +-1 % scale, about the face
centroid); odd ``i`` is the mirror image of ``i - 1`` (so ``i ^ 1`` is always the mirror of
``i``). Nothing is stored: 100,000 models are an index range, not an array.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

# (region weight name, pitch perturbation bound in degrees) in the paper's order
SWAPS = (("nose", 1.0), ("mouth", 1.0), ("eyes", 0.0))
ROTATION_DEG = 1.0
TRANSLATION_FRACTION = 0.01
SCALE_FRACTION = 0.01
# a region's "border band" for the rigid fit: blend weights strictly inside (0, 1) ...
_BAND_LOW, _BAND_HIGH = 1e-3, 0.999


@dataclass(frozen=True)
class FaceSet:
    """The sources and face-region topology data the generator needs.

    sources: (S, V, 3) float64 face-region vertices, metres, model coordinates, aligned.
    weights: region name -> (V,) blend weight in [0, 1] (smooth across a border band).
    symmetry: (V,) int mirror partner of each face vertex (an involution on 0..V-1).
    """

    sources: np.ndarray
    weights: dict[str, np.ndarray]
    symmetry: np.ndarray

    @property
    def n_vertices(self) -> int:
        return self.sources.shape[1]


def rotation(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """(3, 3) rotation: yaw about y (up), pitch about x (to the left), roll about z (out)."""
    y, p, r = np.radians([yaw_deg, pitch_deg, roll_deg])
    ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    return ry @ rx @ rz


def rigid_fit(src: np.ndarray, dst: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares rotation R (3, 3) and translation t (3,) with R src + t ~ dst.

    src, dst: (P, 3); w: (P,) non-negative weights (default uniform). Kabsch, no reflection.
    """
    w = np.ones(len(src)) if w is None else np.asarray(w, np.float64)
    w = w / w.sum()
    cs, cd = w @ src, w @ dst
    h = ((src - cs) * w[:, None]).T @ (dst - cd)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cd - r @ cs


def mirror(vertices: np.ndarray, symmetry: np.ndarray) -> np.ndarray:
    """Mirror image (V, 3) about x = 0, relabelled by the symmetry map (V,)."""
    m = np.asarray(vertices)[symmetry].copy()
    m[:, 0] *= -1
    return m


def replace_region(receiver: np.ndarray, donor: np.ndarray, weight: np.ndarray,
                   pitch_deg: float = 0.0) -> np.ndarray:
    """Receiver (V, 3) with the region of weight (V,) taken from donor (V, 3).

    The donor is first rigidly aligned to the receiver on the region's border band (where the
    two are blended, so their surfaces meet there), then pitched by ``pitch_deg`` about the
    region's weighted centroid, then blended: ``(1 - w) receiver + w donor``. Smooth weights
    and aligned bands leave no seam.
    """
    band = (weight > _BAND_LOW) & (weight < _BAND_HIGH)
    # weight the band towards its middle: both ends matter, the middle matters most
    bw = weight[band] * (1.0 - weight[band])
    if band.sum() < 3:          # a hard 0/1 region has no band: fit on the whole region
        band, bw = weight > 0, None
    r, t = rigid_fit(donor[band], receiver[band], bw)
    aligned = donor @ r.T + t
    if pitch_deg:
        c = weight @ aligned / weight.sum()
        aligned = (aligned - c) @ rotation(0.0, pitch_deg, 0.0).T + c
    w = weight[:, None].astype(np.float64)
    return (1.0 - w) * receiver + w * aligned


@dataclass(frozen=True)
class Recipe:
    """What generated model ``index`` is made of (all drawn from (seed, index // 2))."""

    receiver: int
    donors: dict[str, int]          # region -> donor source
    pitch_deg: dict[str, float]     # region -> pitch perturbation
    rotation_deg: tuple[float, float, float]   # yaw, pitch, roll
    translation: tuple[float, float, float]    # fraction of the face extent per axis
    scale: float
    mirrored: bool


def recipe(n_sources: int, index: int, seed: int) -> Recipe:
    """The random choices behind generated model ``index`` (needs at least 2 sources)."""
    if n_sources < 2:
        raise ValueError("region replacement needs at least two sources")
    pair = index // 2
    # one stream per pair: a model and its mirror share every choice
    rng = np.random.default_rng([seed, pair])
    receiver = pair % n_sources
    donors, pitch = {}, {}
    for name, bound in SWAPS:
        d = int(rng.integers(n_sources - 1))
        donors[name] = d + (d >= receiver)      # any source but the receiver
        pitch[name] = float(rng.uniform(-bound, bound)) if bound else 0.0
    rot = tuple(float(a) for a in rng.uniform(-ROTATION_DEG, ROTATION_DEG, 3))
    tr = tuple(float(a) for a in rng.uniform(-TRANSLATION_FRACTION, TRANSLATION_FRACTION, 3))
    scale = float(1.0 + rng.uniform(-SCALE_FRACTION, SCALE_FRACTION))
    return Recipe(receiver, donors, pitch, rot, tr, scale, bool(index % 2))


def perturb_rigid(vertices: np.ndarray, rotation_deg, translation, scale: float) -> np.ndarray:
    """Similarity perturbation of a shape (V, 3) about its centroid; translation is a
    fraction (3,) of the shape's bounding-box extent per axis."""
    c = vertices.mean(axis=0)
    extent = vertices.max(axis=0) - vertices.min(axis=0)
    r = rotation(*rotation_deg)
    return scale * (vertices - c) @ r.T + c + np.asarray(translation) * extent


def generate(faces: FaceSet, index: int, seed: int) -> np.ndarray:
    """Generated face model ``index`` (V, 3) float64, metres; deterministic in (seed, index)."""
    rc = recipe(len(faces.sources), index, seed)
    v = np.asarray(faces.sources[rc.receiver], np.float64)
    for name, _ in SWAPS:
        v = replace_region(v, np.asarray(faces.sources[rc.donors[name]], np.float64),
                           faces.weights[name], rc.pitch_deg[name])
    v = perturb_rigid(v, rc.rotation_deg, rc.translation, rc.scale)
    return mirror(v, faces.symmetry) if rc.mirrored else v


def generate_batch(faces: FaceSet, indices, seed: int) -> np.ndarray:
    """Generated models (B, V, 3) for an index sequence (B,)."""
    return np.stack([generate(faces, int(i), seed) for i in indices])


def iter_shard(faces: FaceSet, shard_id: int, shard_size: int, seed: int,
               n_total: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """(index, model (V, 3)) for indices shard_id * shard_size ... (+ shard_size), one at a
    time, stopping at ``n_total``: a shard is streamed, never held in memory."""
    start = shard_id * shard_size
    stop = start + shard_size if n_total is None else min(start + shard_size, n_total)
    for i in range(start, stop):
        yield i, generate(faces, i, seed)


# Passes of neighbour averaging over the region weights before blending: the package's
# weights fall from 1 to 0 across only about two edges in places (4-5 mm ICT edges against
# 6-8 mm bands), which left a visible seam (band Laplacian of the displacement ~3x the
# sources'); 10 passes widen the fall-off by a few rings and bring it back to the sources'.
WEIGHT_SMOOTHING = 10


def smooth_weights(weight: np.ndarray, triangles: np.ndarray, passes: int = WEIGHT_SMOOTHING) -> np.ndarray:
    """(V,) weight after ``passes`` of w <- (w + mean of neighbours' w) / 2 on the mesh
    (triangles (F, 3) into 0..V-1); stays in [0, 1]."""
    from ..model.topology import vertex_adjacency

    a = vertex_adjacency(triangles, len(weight))
    deg = np.maximum(np.asarray(a.sum(axis=1)).ravel(), 1)
    w = np.asarray(weight, np.float64)
    for _ in range(passes):
        w = 0.5 * w + 0.5 * (a @ w) / deg
    return w


def face_set(sources: np.ndarray, face: np.ndarray, regions: dict[str, np.ndarray],
             symmetry: np.ndarray, triangles: np.ndarray | None = None,
             smoothing: int = WEIGHT_SMOOTHING) -> FaceSet:
    """Restrict full-topology data to the face region.

    sources: (S, N, 3) full meshes; face: (N,) weight or bool, the face region (> 0.5);
    regions: name -> (N,) weights (must hold the SWAPS names); symmetry: (N,) mirror map,
    which must map the face region onto itself; triangles: (F, 3) full mesh, for smoothing
    the weights over the face-region triangles (``smoothing`` passes; none without them).
    """
    idx = np.flatnonzero(np.asarray(face) > 0.5)
    local = np.full(len(face), -1, np.int64)
    local[idx] = np.arange(len(idx))
    sym = local[np.asarray(symmetry)[idx]]
    if (sym < 0).any():
        raise ValueError("the symmetry map takes face-region vertices outside the face region")
    weights = {name: np.asarray(regions[name], np.float64)[idx] for name, _ in SWAPS}
    if triangles is not None and smoothing:
        tri = local[np.asarray(triangles)]
        tri = tri[(tri >= 0).all(axis=1)]
        weights = {k: smooth_weights(w, tri, smoothing) for k, w in weights.items()}
    return FaceSet(np.asarray(sources, np.float64)[:, idx], weights, sym)
