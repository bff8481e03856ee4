"""What train-refine trains on: the population's maps, the bases' regions and face mask,
and the regional fit as the degradation. Kept apart from ``train`` so that tests can pass
any store, regions and degradation."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .. import artefacts
from ..albedo.model import DATASET_FORMAT
from ..errors import InputError
from .augment import MapStore, soft_regions
from .degrade import Degradation, regional_fit

OFF_FACE = 255                 # label of texels outside every region (texture-bases' convention)


@dataclass
class TrainingData:
    store: MapStore
    regions: np.ndarray        # (K, R, R) float32 soft weights
    face: np.ndarray           # (R, R) bool
    degrade: Degradation
    region_names: list[str]


def read_square_map(path: Path, resolution: int) -> np.ndarray:
    """An EXR map (H, H, 3+) -> (resolution, resolution, 3) float32 (area-averaged when larger)."""
    img = artefacts.read_exr(path)
    if img.ndim != 3 or img.shape[2] < 3 or img.shape[0] != img.shape[1]:
        raise InputError(path, f"expected a square RGB map, got shape {img.shape}")
    if img.shape[0] < resolution:
        raise InputError(path, f"map is {img.shape[0]} px, smaller than the bases' {resolution} px: "
                               "regenerate the population at that resolution")
    img = np.ascontiguousarray(img[..., :3], np.float32)
    return img if img.shape[0] == resolution else cv2.resize(img, (resolution, resolution), interpolation=cv2.INTER_AREA)


def population_maps(dataset: Path) -> tuple[list[Path], list[Path]]:
    """Albedo and normal EXR paths of every subject of a head dataset."""
    doc = artefacts.read_json(dataset / "dataset.json", DATASET_FORMAT)
    albedo = [dataset / s["albedo"] for s in doc["subjects"]]
    normal = [dataset / s["normal"] for s in doc["subjects"]]
    missing = [p for p in albedo + normal if not p.is_file()]
    if missing:
        raise InputError(missing[0], f"map missing ({len(missing)} of {len(albedo) + len(normal)})")
    if len(albedo) < 2:
        raise InputError(dataset, f"region replacement needs at least two heads, the dataset has {len(albedo)}")
    return albedo, normal


def from_bases(dataset: Path, bases, feather_px: float | None = None, cache: int = 32) -> TrainingData:
    """Training data of a population folder and loaded ``texture.bases`` (maps at bases.hi)."""
    albedo, normal = population_maps(dataset)
    # a head of the population must show its resolution before any training starts
    read_square_map(albedo[0], bases.hi)
    labels = np.asarray(bases.labels_hi)
    feather = bases.hi / 512 if feather_px is None else feather_px      # 4 texels at 2048
    weight_lo = (np.asarray(bases.labels_lo) != OFF_FACE).astype(np.float32)
    return TrainingData(MapStore(albedo, normal, bases.hi, read_square_map, cache),
                        soft_regions(labels, len(bases.regions), feather), labels != OFF_FACE,
                        regional_fit(bases, weight_lo), list(bases.regions))
