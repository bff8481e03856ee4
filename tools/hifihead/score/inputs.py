"""Reading the inputs of the scorers: meshes, vertex sets, landmarks, transforms, ground truth.

Each reader checks what it reads and raises InputError naming the file and the problem.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import artefacts
from ..errors import InputError

TRUTH_FORMAT = "hifihead.capture-truth/1"


def read_mesh(path: Path, what: str) -> tuple[np.ndarray, np.ndarray]:
    mesh = artefacts.read_ply(path)
    faces = mesh.get("faces")
    if faces is None or len(faces) == 0:
        raise InputError(path, f"{what} mesh has no faces (a triangle mesh is needed)")
    v = mesh["vertices"].astype(np.float64)
    if not np.isfinite(v).all():
        raise InputError(path, f"{what} mesh has non-finite vertex coordinates")
    if faces.min() < 0 or faces.max() >= len(v):
        raise InputError(path, f"{what} mesh has face indices out of range")
    return v, faces


def _unwrap(data, path: Path, keys: tuple[str, ...]):
    if isinstance(data, dict):
        for k in keys:
            if k in data:
                return data[k]
        raise InputError(path, f"expected a JSON list or an object with one of {', '.join(keys)}")
    return data


def read_vertex_indices(path: Path, n_vertices: int) -> np.ndarray:
    data = _unwrap(artefacts.read_json(path), path, ("indices", "vertices", "face_vertices"))
    try:
        idx = np.asarray(data, np.int64).ravel()
    except (TypeError, ValueError):
        raise InputError(path, "face vertices must be a list of integer vertex indices") from None
    if len(idx) < 3:
        raise InputError(path, "face region needs at least 3 vertices")
    if idx.min() < 0 or idx.max() >= n_vertices:
        raise InputError(path, f"vertex index out of range for a mesh of {n_vertices} vertices")
    return idx


def read_landmarks(data, path: Path) -> np.ndarray:
    data = _unwrap(data, path, ("landmarks68", "landmarks"))
    try:
        lm = np.asarray(data, np.float64)
    except (TypeError, ValueError):
        lm = np.zeros(0)
    if lm.shape != (68, 3) or not np.isfinite(lm).all():
        raise InputError(path, f"landmarks must be 68 finite [x, y, z] points, got shape {lm.shape}")
    return lm


def read_matrix(data, path: Path) -> np.ndarray:
    data = _unwrap(data, path, ("gt_to_pred", "matrix", "model_to_camera"))
    try:
        t = np.asarray(data, np.float64).reshape(4, 4)
    except (TypeError, ValueError):
        raise InputError(path, "expected a 4x4 matrix (16 numbers, row-major, or 4 rows of 4)") from None
    if not np.isfinite(t).all() or not np.allclose(t[3], [0, 0, 0, 1]):
        raise InputError(path, "not an affine 4x4 matrix (last row must be 0 0 0 1)")
    r = t[:3, :3]
    s = np.cbrt(np.linalg.det(r))
    if not s > 0 or not np.allclose(r.T @ r / s ** 2, np.eye(3), atol=1e-4):
        raise InputError(path, "not a rigid or similarity transform")
    return t


def read_truth(truth_dir: Path) -> tuple[dict, Path]:
    path = truth_dir / "truth.json" if truth_dir.is_dir() or not truth_dir.suffix else truth_dir
    return artefacts.read_json(path, TRUTH_FORMAT), path


def read_sidecar(pred: Path) -> dict:
    side = pred.with_suffix(".json")
    if not side.exists():
        return {}
    data = artefacts.read_json(side)
    return data if isinstance(data, dict) else {}
