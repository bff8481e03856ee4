"""The global PCA albedo model: mean map + principal maps, one standard deviation per mode.

Package layout (manifest schema ``data_schema/albedo-model.v1.schema.json``)::

    models/albedo/
      albedo.json   manifest: source dataset, resolution, components, explained variance
      mean.exr      (R, R, 3) float32 mean linear-RGB albedo of UV tile 0
      basis.npy     (K, R, R, 3) float16/float32: mode k at +1 std (albedo = mean + c @ basis)

Coefficients c_k ~ N(0, 1). The maps follow the dataset's texel convention (row 0 = v 1).
PCA runs on the Gram matrix (S x S) of the centred maps: S is small (paper: 200 maps, 199
modes) while a 512 map has 786k values.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .. import artefacts
from ..arrays import float32
from ..errors import InputError

FORMAT = "hifihead.albedo-model/1"
DATASET_FORMAT = "hifihead.head-dataset/1"


@dataclass
class AlbedoModel:
    mean: np.ndarray          # (R, R, 3) float32
    basis: np.ndarray         # (K, R, R, 3) float16/float32, memory-mapped
    manifest: dict[str, Any] = field(default_factory=dict)

    @property
    def resolution(self) -> int:
        return self.mean.shape[0]

    @property
    def n_components(self) -> int:
        return self.basis.shape[0]

    def albedo(self, coeffs: np.ndarray | None = None) -> np.ndarray:
        """(R, R, 3) float32 map for coefficients (<= K,)."""
        out = self.mean.astype(np.float32).copy()
        if coeffs is not None and len(coeffs):
            c = np.asarray(coeffs, np.float32)
            # one mode at a time: converting the whole float16 basis (K x 512^2 x 3) to float32
            # first cost ~1 s, mostly page faults of the temporary, for a 3 MB result; each mode
            # cast by ``arrays.float32`` makes the sum ~6x faster than numpy's cast in the product
            tmp = np.empty_like(out)
            for k in range(len(c)):
                np.multiply(float32(self.basis[k]), c[k], out=tmp)
                out += tmp
        return out


def read_map(path: Path, resolution: int) -> np.ndarray:
    """An albedo EXR (H, W, 3) -> (resolution, resolution, 3) float32 (area-averaged)."""
    img = artefacts.read_exr(path)
    if img.ndim != 3 or img.shape[2] < 3 or img.shape[0] != img.shape[1]:
        raise InputError(path, f"expected a square RGB albedo map, got shape {img.shape}")
    img = np.ascontiguousarray(img[..., :3], np.float32)
    if img.shape[0] != resolution:
        interp = cv2.INTER_AREA if img.shape[0] > resolution else cv2.INTER_LINEAR
        img = cv2.resize(img, (resolution, resolution), interpolation=interp)
    return img


def dataset_maps(dataset: Path) -> list[Path]:
    """The albedo paths of a head dataset folder (DATASET/dataset.json, head-dataset/1)."""
    doc = artefacts.read_json(dataset / "dataset.json", DATASET_FORMAT)
    paths = [dataset / s["albedo"] for s in doc["subjects"]]
    missing = [p for p in paths if not p.is_file()]
    if missing:
        raise InputError(missing[0], f"albedo map missing ({len(missing)} of {len(paths)} subjects)")
    return paths


def pca(maps: np.ndarray, n_components: int | None = None,
        overwrite: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PCA of S flattened maps (S, D) float32 (``overwrite``: centre float32 ``maps`` in place,
    saving a copy of the data matrix).

    Returns mean (D,), basis (K, D) float32 scaled to one std per mode, and the variances
    (K,) float64; K = min(n_components, S - 1) (modes with zero variance dropped).
    """
    X = np.asarray(maps, np.float32)
    s = len(X)
    if s < 2:
        raise ValueError("PCA needs at least two maps")
    mean = X.mean(axis=0, dtype=np.float64).astype(np.float32)
    if overwrite and X is maps:
        X -= mean
    else:
        X = X - mean
    gram = _gram(X)
    lam, V = np.linalg.eigh(gram)
    order = np.argsort(lam)[::-1]
    lam, V = lam[order], V[:, order]
    k = s - 1 if n_components is None else min(n_components, s - 1)
    keep = lam[:k] > lam[0] * 1e-10
    lam, V = lam[:k][keep], V[:, :k][:, keep]
    # unit direction u = X^T v / sqrt(lam); one std = sqrt(lam / (S - 1)): basis = X^T v / sqrt(S - 1)
    basis = (V.T.astype(np.float32) @ X) / np.float32(np.sqrt(s - 1))
    return mean, basis, lam / (s - 1)


def _gram(X: np.ndarray, chunk: int = 1 << 16) -> np.ndarray:
    """X X^T in float64, accumulated over column chunks (bounded extra memory)."""
    g = np.zeros((len(X), len(X)), np.float64)
    for i in range(0, X.shape[1], chunk):
        b = X[:, i:i + chunk].astype(np.float64)
        g += b @ b.T
    return g


def build(paths: list[Path], resolution: int = 512, n_components: int | None = None,
          iterate: Callable[[list[Path]], Iterable[Path]] = iter) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PCA albedo model from albedo EXRs: mean (R, R, 3), basis (K, R, R, 3), variances (K,).

    Maps are read one at a time into one preallocated (S, R*R*3) float32 matrix
    (200 maps at 512: 630 MB), centred in place.
    """
    d = resolution * resolution * 3
    X = np.empty((len(paths), d), np.float32)
    for i, p in enumerate(iterate(paths)):   # iterate: e.g. a progress bar
        X[i] = read_map(p, resolution).reshape(-1)
    mean, basis, var = pca(X, n_components, overwrite=True)    # peak: data + basis, 2 x 630 MB at 200 x 512
    del X
    return (mean.reshape(resolution, resolution, 3), basis.reshape(-1, resolution, resolution, 3), var)


def save(out: Path, mean: np.ndarray, basis: np.ndarray, variances: np.ndarray, source: dict[str, Any],
         half: bool = True) -> Path:
    """Write an albedo package folder atomically; returns the manifest path."""
    total = float(variances.sum())
    manifest = {
        "source": source,
        "resolution": int(mean.shape[0]),
        "uv_tile": 0,
        "color": "linear sRGB primaries, diffuse albedo",
        "texel_convention": "row 0 = v 1 (top); texel (r, c) centre at u = (c + 0.5) / R, v = 1 - (r + 0.5) / R",
        "n_components": int(len(basis)),
        "coefficients": "albedo = mean + sum_k c_k basis[k], c_k ~ N(0, 1) (basis scaled to one std)",
        "files": {"mean": "mean.exr", "basis": "basis.npy"},
        "basis_dtype": "float16" if half else "float32",
        "std": np.sqrt(variances).tolist(),
        "explained_variance_ratio": (variances / total if total > 0 else variances * 0).tolist(),
    }
    with artefacts.atomic_dir(out) as tmp:
        artefacts.write_exr(tmp / "mean.exr", mean)
        np.save(tmp / "basis.npy", np.ascontiguousarray(basis, np.float16 if half else np.float32))
        artefacts.write_json(tmp / "albedo.json", manifest, FORMAT)
    return out / "albedo.json"


def load(root: str | Path) -> AlbedoModel:
    """Load an albedo package (basis memory-mapped read-only)."""
    root = Path(root)
    manifest = artefacts.read_json(root / "albedo.json", FORMAT)
    mean = artefacts.read_exr(root / manifest["files"]["mean"])
    try:
        basis = np.load(root / manifest["files"]["basis"], mmap_mode="r")
    except (OSError, ValueError) as e:
        raise InputError(root, f"incomplete or corrupt albedo package ({e})") from None
    if mean.ndim != 3 or basis.shape[1:] != mean.shape:
        raise InputError(root, f"basis {basis.shape} does not match mean {mean.shape}")
    return AlbedoModel(mean.astype(np.float32), basis, manifest)
