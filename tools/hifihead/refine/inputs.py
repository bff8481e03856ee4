"""Reading refine-maps' input: a regional-fit folder (contract: regional-fit.json, format
``hifihead.regional-fit/1``, with albedo_2048.exr and normal_2048.exr, or the names its
``files`` give)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import artefacts
from ..errors import InputError

REGIONAL_FORMAT = "hifihead.regional-fit/1"


@dataclass
class FittedMaps:
    albedo: np.ndarray          # (R, R, 3) float32 linear RGB
    normal: np.ndarray          # (R, R, 3) float32 unit tangent-space
    albedo_path: Path
    normal_path: Path

    @property
    def resolution(self) -> int:
        return self.albedo.shape[0]


def _map(path: Path, what: str) -> np.ndarray:
    if not path.is_file():
        raise InputError(path, f"{what} map missing")
    img = artefacts.read_exr(path)
    if img.ndim != 3 or img.shape[2] < 3 or img.shape[0] != img.shape[1]:
        raise InputError(path, f"expected a square RGB {what} map, got shape {img.shape}")
    img = np.ascontiguousarray(img[..., :3], np.float32)
    if not np.isfinite(img).all():
        raise InputError(path, f"{what} map holds NaN or infinite texels")
    return img


def read_regional(folder: Path) -> FittedMaps:
    """The fitted hi-resolution maps of a regional-fit folder; normals made unit length."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "regional-fit folder not found")
    doc = artefacts.read_json(folder / "regional-fit.json")
    if doc.get("format") != REGIONAL_FORMAT:
        raise InputError(folder / "regional-fit.json", f"format is {doc.get('format')!r}, expected {REGIONAL_FORMAT!r}")
    files = doc.get("files") if isinstance(doc.get("files"), dict) else {}
    a_path = folder / str(files.get("albedo", "albedo_2048.exr"))
    n_path = folder / str(files.get("normal", "normal_2048.exr"))
    albedo, normal = _map(a_path, "albedo"), _map(n_path, "normal")
    if normal.shape != albedo.shape:
        raise InputError(n_path, f"normal map {normal.shape[:2]} and albedo map {albedo.shape[:2]} differ in size")
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-6)
    return FittedMaps(albedo, normal, a_path, n_path)
