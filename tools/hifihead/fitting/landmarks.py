"""Landmark correspondences between detected points and the morphable model's surface.

A model point is a barycentric point on a triangle: position = sum_k b_k v[tri_k]. Two kinds:

- the 68 Multi-PIE points: ICT's own landmark vertices (``vertex_sets["landmarks68"]``),
  except the jaw contour (0..16), which is matched per view by sliding (``shape_init``);
- MediaPipe points whose surface position is consistent across heads and poses (small
  ``spread_mm`` in the correspondence table), as barycentric points.

Weights follow the reference fit: eyes, nose and mouth count twice the rest, seven key points
(eye corners, nose tip, mouth corners) four times.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

TABLE = Path(__file__).resolve().parents[1] / "frames" / "data" / "mediapipe_to_ict.json"

CONTOUR = np.arange(0, 17)                      # Multi-PIE jaw contour
INNER = np.arange(17, 68)
_EYES, _NOSE, _MOUTH = np.arange(36, 48), np.arange(27, 36), np.arange(48, 68)
KEY7 = np.array([36, 39, 42, 45, 30, 48, 54])  # eye corners, nose tip, mouth corners


@cache
def mediapipe_table(path: Path = TABLE) -> dict:
    return json.loads(Path(path).read_text())


def multipie_weights() -> np.ndarray:
    """(68,) relative weights: 1, 2 for eyes/nose/mouth, 4 for the seven key points."""
    w = np.ones(68)
    w[np.r_[_EYES, _NOSE, _MOUTH]] = 2.0
    w[KEY7] = 4.0
    return w


@dataclass
class Correspondences:
    """L model points with the detections they match in one view.

    vertices: (L, 3) int vertex indices; bary: (L, 3) weights; observed: (L, 3) camera-frame
    points (metres); weight: (L,); kind: (L,) str labels ("mp68", "mediapipe").
    """

    vertices: np.ndarray
    bary: np.ndarray
    observed: np.ndarray
    weight: np.ndarray
    kind: np.ndarray

    def __len__(self) -> int:
        return len(self.observed)


def points_on(vertices: np.ndarray, idx: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Barycentric points (L, 3) of a shape (N, 3): idx (L, 3) vertex ids, bary (L, 3)."""
    return np.einsum("lk,lkd->ld", bary, np.asarray(vertices)[idx])


def _as_points(points: list) -> tuple[np.ndarray, np.ndarray]:
    """JSON list of [x, y, z] or null -> (L, 3) float64 (NaN for null), valid (L,) bool."""
    arr = np.array([[np.nan] * 3 if p is None else p for p in points], np.float64)
    return arr, np.isfinite(arr).all(axis=1)


def view_correspondences(view: dict, model_landmarks68: np.ndarray, triangles: np.ndarray,
                         max_spread_mm: float = 4.0, mediapipe_weight: float = 0.5
                         ) -> tuple[Correspondences, np.ndarray]:
    """Fixed correspondences of one views.json entry, and its contour observations.

    model_landmarks68: (68,) ICT landmark vertex ids; triangles: (F, 3) of the model.
    Returns (inner correspondences, contour (17, 3) camera points with NaN where missing).
    """
    mp68, ok68 = _as_points(view["multipie68"]["points3d"])
    w68 = multipie_weights()
    ids = INNER[ok68[INNER]]
    vert = [np.stack([model_landmarks68[ids]] * 3, axis=1)]
    bary = [np.tile([1.0, 0.0, 0.0], (len(ids), 1))]
    obs, wt, kind = [mp68[ids]], [w68[ids]], [np.full(len(ids), "mp68")]

    lm = view["landmarks"]
    if lm["scheme"] == "mediapipe478":
        pts, ok = _as_points(lm["points3d"])
        table = mediapipe_table()
        contour_mp = set(table["to_multipie68"][:17])   # outline points slide; never fixed
        rows = [p for p in table["points"] if p["spread_mm"] <= max_spread_mm and ok[p["index"]]
                and p["index"] not in contour_mp]
        if rows:
            tri = np.array([p["triangle"] for p in rows])
            vert.append(np.asarray(triangles)[tri])
            bary.append(np.array([p["bary"] for p in rows], np.float64))
            obs.append(pts[[p["index"] for p in rows]])
            # tighter table points count more, down to half at the spread limit
            spread = np.array([p["spread_mm"] for p in rows])
            wt.append(mediapipe_weight * (1.0 - 0.5 * spread / max_spread_mm))
            kind.append(np.full(len(rows), "mediapipe"))
    corr = Correspondences(np.concatenate(vert).astype(np.int64), np.concatenate(bary),
                           np.concatenate(obs), np.concatenate(wt), np.concatenate(kind))
    return corr, mp68[CONTOUR]


def jaw_polyline(vertex_sets: dict, extended: bool = True) -> list[np.ndarray]:
    """Vertex id chains of the left and right jaw lines (each ordered from the chin outwards)."""
    suffix = "_extended" if extended and "jawline_left_extended" in vertex_sets else ""
    return [np.asarray(vertex_sets[f"jawline_{s}{suffix}"], np.int64) for s in ("left", "right")]


def nearest_on_polylines(points: np.ndarray, vertices: np.ndarray, chains: list[np.ndarray]
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest point on any segment of the chains for each query point.

    points: (M, 3); vertices: (N, 3); chains: vertex id arrays. Returns (M, 3) vertex ids,
    (M, 3) barycentric weights (third corner weight 0) and (M,) distances.
    """
    seg = np.concatenate([np.stack([c[:-1], c[1:]], axis=1) for c in chains])   # (S, 2)
    a, b = vertices[seg[:, 0]], vertices[seg[:, 1]]
    ab = b - a
    t = np.einsum("msd,sd->ms", points[:, None] - a[None], ab) / np.maximum((ab * ab).sum(1), 1e-12)
    t = np.clip(t, 0.0, 1.0)
    q = a[None] + t[..., None] * ab[None]
    d = np.linalg.norm(points[:, None] - q, axis=-1)
    best = d.argmin(axis=1)
    m = np.arange(len(points))
    tb = t[m, best]
    ids = np.stack([seg[best, 0], seg[best, 1], seg[best, 1]], axis=1)
    bary = np.stack([1.0 - tb, tb, np.zeros_like(tb)], axis=1)
    return ids, bary, d[m, best]
