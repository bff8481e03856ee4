"""The networks folder (models/refine) written by ``hifihead model train-refine``.

Layout (manifest schema ``data_schema/refine-networks.v2.schema.json``)::

    models/refine/
      refine.json      manifest: resolution, network specs, file checksums, training record
      albedo_net.npz   weights of the albedo generator (its torch state dict: same keys, float32)
      normal_net.npz   weights of the normal generator
      face_mask.png    (R, R) uint8 face region of the UV tile the networks refine (255 = face)
      loss_curve.png   the training losses
      regions.png      (R, R) uint8 the bases' region index per texel (255 off the face), with
                       the band-energy calibration in refine.json (``calibration``; optional:
                       folders without them refine without calibration)

Discriminators are training-only and not stored. The weights are plain arrays so that CPU
inference (``forward``) needs no torch; ``networks.Generator.from_arrays`` makes a torch module
of them (training, GPU inference). Loading checks the manifest, the files' SHA-256 and that
each array has its network's shape, so a corrupt or foreign file is an ``InputError``, not a
traceback. Version 1 folders (torch pickles) are refused: rebuild with train-refine.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import artefacts
from ..errors import InputError
from .calibrate import Calibration
from .forward import ArrayGenerator, weight_shapes
from .spec import GeneratorSpec

FORMAT = "hifihead.refine-networks/2"
FILES = {"albedo": "albedo_net.npz", "normal": "normal_net.npz", "face_mask": "face_mask.png",
         "loss_curve": "loss_curve.png", "regions": "regions.png"}


@dataclass
class Networks:
    albedo: ArrayGenerator
    normal: ArrayGenerator
    face: np.ndarray              # (R, R) bool
    manifest: dict[str, Any]
    labels: np.ndarray | None = None          # (R, R) uint8 region index (255 off the face)
    calibration: Calibration | None = None    # per-region band-energy calibration (calibrate.py)

    @property
    def resolution(self) -> int:
        return int(self.manifest["resolution"])


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save(out: Path, albedo: ArrayGenerator, normal: ArrayGenerator, face: np.ndarray, manifest: dict[str, Any],
         loss_curve_png: np.ndarray | None, labels: np.ndarray | None = None,
         calibration: Calibration | None = None) -> Path:
    """Write the networks folder atomically; ``manifest`` gets networks, files and checksums
    (and the calibration with the region labels it needs, when given). A torch generator is
    stored through ``networks.Generator.to_arrays``."""
    with artefacts.atomic_dir(out) as tmp:
        np.savez(tmp / FILES["albedo"], **albedo.weights)
        np.savez(tmp / FILES["normal"], **normal.weights)
        artefacts.write_image(tmp / FILES["face_mask"], np.where(face, 255, 0).astype(np.uint8))
        calibrated = calibration is not None and labels is not None
        files = {k: v for k, v in FILES.items()
                 if (k != "loss_curve" or loss_curve_png is not None) and (k != "regions" or calibrated)}
        if loss_curve_png is not None:
            artefacts.write_image(tmp / FILES["loss_curve"], loss_curve_png)
        if calibrated:
            artefacts.write_image(tmp / FILES["regions"], np.asarray(labels, np.uint8))
            manifest = {**manifest, "calibration": calibration.to_dict()}
        doc = {**manifest, "resolution": int(face.shape[0]), "files": files,
               "networks": {"albedo": albedo.spec.to_dict(), "normal": normal.spec.to_dict()},
               "sha256": {k: sha256(tmp / FILES[k]) for k in ("albedo", "normal")}}
        artefacts.write_json(tmp / "refine.json", doc, FORMAT)
    return out / "refine.json"


def _generator(folder: Path, doc: dict, key: str) -> ArrayGenerator:
    path = folder / FILES[key]
    if not path.is_file():
        raise InputError(path, "network file missing")
    if sha256(path) != doc["sha256"][key]:
        raise InputError(path, "network file does not match its checksum in refine.json (corrupt or replaced)")
    spec = GeneratorSpec(**doc["networks"][key])
    try:
        with np.load(path, allow_pickle=False) as z:
            weights = {k: np.asarray(z[k], np.float32) for k in z.files}
    except Exception as e:       # numpy raises many types for a file that is not an npz of arrays
        raise InputError(path, f"not a {key} network of this refine-networks format ({type(e).__name__})") from None
    want = weight_shapes(spec)
    bad = sorted(k for k in want.keys() | weights.keys() if k not in weights or weights[k].shape != want.get(k))
    if bad:
        raise InputError(path, f"not the {key} network of its spec in refine.json (weights {', '.join(bad[:3])} "
                               f"missing, extra or of another shape)")
    return ArrayGenerator(spec, weights)


def load(folder: str | Path) -> Networks:
    """Read a networks folder; any missing, corrupt or foreign part is an InputError."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "networks folder not found (build it with 'hifihead model train-refine')")
    doc = artefacts.read_json(folder / "refine.json", FORMAT)
    mask = artefacts.read_image(folder / FILES["face_mask"])
    if mask.ndim != 2 or mask.shape != (doc["resolution"], doc["resolution"]):
        raise InputError(folder / FILES["face_mask"], f"expected a {doc['resolution']} px greyscale mask, got {mask.shape}")
    labels, calibration = None, None
    if "calibration" in doc:
        labels = artefacts.read_image(folder / FILES["regions"])
        if labels.shape != mask.shape:
            raise InputError(folder / FILES["regions"], f"expected a {doc['resolution']} px region map, got {labels.shape}")
        try:
            calibration = Calibration.from_dict(doc["calibration"])
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(folder / "refine.json", f"calibration unreadable ({type(e).__name__})") from None
    return Networks(_generator(folder, doc, "albedo"), _generator(folder, doc, "normal"), mask > 127, doc,
                    labels, calibration)
