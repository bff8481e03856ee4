"""Reconstructions to render for the likeness evaluation, read from the stages' folders.

Each loader returns a ``Posed``: a head (``stills.generic_head``: the reconstruction's shape
and face albedo, fixed colours elsewhere) and the front view's model -> upright camera pose
the stage estimated, so its still render shows the face as the capture's front photo does.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import artefacts
from ..capture.camera import rotation_matrix
from ..errors import InputError
from ..model.package import MorphableModel
from ..synth.scene import SimHead
from .stills import generic_head


@dataclass
class Posed:
    head: SimHead
    model_to_camera: np.ndarray     # (4, 4) model -> upright front camera


def _front(doc: dict, key: str, path: Path) -> np.ndarray:
    ref = doc["reference"]["group"]
    for v in doc["views_used"]:
        if v["group"] == ref:
            return np.asarray(v[key], np.float64).reshape(4, 4)
    raise InputError(path, f"no view of the reference group {ref!r} in views_used")


def _albedo(path: Path) -> np.ndarray:
    return artefacts.read_exr(path)[..., :3].astype(np.float32)


def optimize_fit(model: MorphableModel, opt_dir: Path, basis_only: bool = False) -> Posed:
    """optimize's fit (mesh.ply + albedo.exr at its front pose); ``basis_only``: without the
    vertex refinement's identity_offset.npy (the basis shape it refined)."""
    doc = artefacts.read_json(opt_dir / "optimize.json")
    v = artefacts.read_ply(opt_dir / "mesh.ply")["vertices"].astype(np.float64)
    if basis_only and (opt_dir / "identity_offset.npy").exists():
        v = v - np.load(opt_dir / "identity_offset.npy").astype(np.float64)
    head = generic_head(model, v, _albedo(opt_dir / "albedo.exr"), str(opt_dir))
    return Posed(head, _front(doc, "model_to_camera", opt_dir / "optimize.json"))


def fit_init_fit(model: MorphableModel, init_dir: Path) -> Posed:
    """fit-init's landmark fit (mesh.ply + albedo_init.exr at its front pose)."""
    doc = artefacts.read_json(init_dir / "fit-init.json")
    front = doc["front"]
    pose = next((p for p in doc["poses"] if p["group"] == front), None)
    if pose is None:
        raise InputError(init_dir / "fit-init.json", f"no pose of the front group {front!r}")
    v = artefacts.read_ply(init_dir / "mesh.ply")["vertices"].astype(np.float64)
    head = generic_head(model, v, _albedo(init_dir / "albedo_init.exr"), str(init_dir))
    return Posed(head, np.asarray(pose["model_to_camera"], np.float64).reshape(4, 4))


def mean_face(model: MorphableModel, mean_albedo: np.ndarray, model_to_camera: np.ndarray) -> Posed:
    """The model's mean shape with the albedo model's mean, at a given pose: no identity at all."""
    return Posed(generic_head(model, model.mean.astype(np.float64), mean_albedo, "mean"), model_to_camera)


def ground_truth(model: MorphableModel, truth_dir: Path, subject_dir: Path, frame: int) -> Posed:
    """The simulated capture's own head (population subject: mesh.ply + albedo.exr) at its
    true pose in capture frame ``frame`` (truth.json, turned upright)."""
    doc = artefacts.read_json(truth_dir / "truth.json")
    f = next((f for f in doc["frames"] if f["index"] == frame), None)
    if f is None:
        raise InputError(truth_dir / "truth.json", f"no frame {frame}")
    T = np.asarray(f["model_to_camera"], np.float64).reshape(4, 4)
    up = np.eye(4)
    up[:3, :3] = rotation_matrix(int(doc.get("rotation_to_upright", 0)))
    v = artefacts.read_ply(subject_dir / "mesh.ply")["vertices"].astype(np.float64)
    head = generic_head(model, v, _albedo(subject_dir / "albedo.exr"), str(subject_dir))
    return Posed(head, up @ T)
