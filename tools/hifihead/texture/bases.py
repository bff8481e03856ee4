"""Regional pyramid bases: per face sub-region, one PCA of (albedo lo, albedo hi, normal hi).

Package layout (manifest schema ``data_schema/texture-bases.v1.schema.json``)::

    models/texture/
      texture-bases.json  manifest: resolutions, regions (texel and mode counts, std), source
      regions.npz         labels_lo (r, r) uint8 and labels_hi (H, H) uint8 (index into
                          regions, 255 off the face charts)
      regions.png         the labels as a picture (colours listed in the manifest)
      mean.npy            (D,) float32: every region's mean sample, concatenated
      basis_<region>.npy  (D_k, K_k) float16: region k's modes at one standard deviation
      tv.npz              the fit's total-variation normal matrix of all modes (precomputed)

A sample of region k is the vector [albedo_lo (n_k, 3) | albedo_hi (16 n_k, 3) |
normal_hi (16 n_k, 3)] over its texels in raster order (``labels == k``), so coefficients
fitted on the first 3 n_k rows give the high-resolution albedo and normal from the others.
Modes are stored texel-major (D_k, K_k) so that the low part is one contiguous block.

The build streams: each head's maps are read once and written, float16, into a scratch file
laid out chunk by chunk (all heads of a chunk contiguous); the Gram matrix of every region
(heads x heads) is accumulated over chunks and the modes are produced chunk by chunk, so
memory is bounded by one chunk of all heads, whatever the population size or resolution.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .. import artefacts
from ..albedo.model import _gram, dataset_maps, read_map
from ..errors import InputError
from ..model.package import MorphableModel
from . import regions as reg
from .regional import tv_normal_matrix

FORMAT = "hifihead.texture-bases/1"
CHUNK_BYTES = 256 << 20          # float32 bytes of one chunk of all heads held in memory


@dataclass
class RegionalBases:
    """A loaded texture-bases package (modes memory-mapped).

    lo, hi: map resolutions; regions: region names; labels_lo (lo, lo), labels_hi (hi, hi)
    uint8 region index (255 off the charts); index_lo[k], index_hi[k]: flat texel indices of
    region k in raster order; mean[k] (D_k,) float32; basis[k] (D_k, K_k) float16 memmap;
    tv_matrix (K, K) float64 and tv_mean (K,) over all regions' modes in order.
    """

    lo: int
    hi: int
    regions: list[str]
    labels_lo: np.ndarray
    labels_hi: np.ndarray
    index_lo: list[np.ndarray]
    index_hi: list[np.ndarray]
    mean: list[np.ndarray]
    basis: list[np.ndarray]
    tv_matrix: np.ndarray
    tv_mean: np.ndarray
    manifest: dict[str, Any] = field(default_factory=dict)
    _lo: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict, repr=False)
    _fill: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    @property
    def n_components(self) -> list[int]:
        return [b.shape[1] for b in self.basis]

    def lo_part(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Region k's low-resolution albedo: mean (n_k, 3) and modes (n_k, 3, K_k) float32
        (converted once, then cached: repeated fits, e.g. refine-maps' training, reuse it)."""
        if k not in self._lo:
            n = len(self.index_lo[k])
            self._lo[k] = (self.mean[k][:3 * n].reshape(n, 3),
                           np.asarray(self.basis[k][:3 * n], np.float32).reshape(n, 3, -1))
        return self._lo[k]

    def hi_fill(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) (hi, hi) of each texel's nearest chart texel, to pad synthesized maps
        (computed once)."""
        if self._fill is None:
            from ..render.uv import nearest_inside_approx

            self._fill = nearest_inside_approx(self.labels_hi != reg.OUTSIDE)
        return self._fill


def sample_layout(labels_lo: np.ndarray, labels_hi: np.ndarray, n_regions: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Flat texel indices per region at both resolutions (raster order)."""
    lo = labels_lo.ravel()
    hi = labels_hi.ravel()
    return ([np.flatnonzero(lo == k) for k in range(n_regions)], [np.flatnonzero(hi == k) for k in range(n_regions)])


def read_normal(path: Path, resolution: int) -> np.ndarray:
    """A tangent-space normal EXR -> (R, R, 3) float32 unit vectors (area-averaged, renormalised)."""
    n = read_map(path, resolution)
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-6)


def head_samples(albedo: Path, normal: Path, lo: int, hi: int, index_lo: list[np.ndarray],
                 index_hi: list[np.ndarray]) -> list[np.ndarray]:
    """One head's sample vector per region (D_k,) float32."""
    a_hi = read_map(albedo, hi).reshape(-1, 3)
    a_lo = cv2.resize(a_hi.reshape(hi, hi, 3), (lo, lo), interpolation=cv2.INTER_AREA).reshape(-1, 3)
    g_hi = read_normal(normal, hi).reshape(-1, 3)
    return [np.concatenate([a_lo[il].ravel(), a_hi[ih].ravel(), g_hi[ih].ravel()])
            for il, ih in zip(index_lo, index_hi)]


def _chunks(size: int, n_heads: int) -> list[tuple[int, int]]:
    step = max(1 << 14, CHUNK_BYTES // (4 * n_heads))
    return [(a, min(a + step, size)) for a in range(0, size, step)]


def build(model: MorphableModel, albedo_paths: list[Path], normal_paths: list[Path], lo: int, hi: int,
          out: Path, source: dict[str, Any], n_components: int | None = None,
          iterate: Callable[[list[int]], Iterable[int]] = iter) -> Path:
    """Build a texture-bases package from the heads' albedo and normal maps into ``out``.

    Modes kept per region: min(n_components, heads - 1), dropping zero-variance ones.
    Returns the manifest path.
    """
    s = len(albedo_paths)
    if hi % lo:
        raise ValueError(f"hi ({hi}) must be a multiple of lo ({lo})")
    labels_lo = reg.region_labels(model, lo)
    labels_hi = reg.upsample_labels(labels_lo, reg.face_inside(model, hi))
    index_lo, index_hi = sample_layout(labels_lo, labels_hi, len(reg.NAMES))
    sizes = [3 * len(a) + 6 * len(b) for a, b in zip(index_lo, index_hi)]
    chunks = [_chunks(d, s) for d in sizes]
    half = np.dtype(np.float16).itemsize

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=".texture-scratch-") as scratch, \
            artefacts.atomic_dir(out) as tmp:
        # pass 1: heads -> scratch (chunk-major, all heads of a chunk contiguous) + the mean
        offsets, pos = [], 0
        for k, cs in enumerate(chunks):
            offsets.append([])
            for a, b in cs:
                offsets[k].append(pos)
                pos += s * (b - a) * half
        total = [np.zeros(d, np.float64) for d in sizes]
        with open(Path(scratch) / "samples.f16", "wb") as f:
            f.truncate(pos)
            for i in iterate(list(range(s))):
                for k, x in enumerate(head_samples(albedo_paths[i], normal_paths[i], lo, hi, index_lo, index_hi)):
                    total[k] += x
                    for (a, b), off in zip(chunks[k], offsets[k]):
                        f.seek(off + i * (b - a) * half)
                        f.write(x[a:b].astype(np.float16).tobytes())
        means = [(t / s).astype(np.float32) for t in total]
        del total

        def chunk(k: int, j: int) -> np.ndarray:
            a, b = chunks[k][j]
            x = np.fromfile(Path(scratch) / "samples.f16", np.float16, s * (b - a), offset=offsets[k][j])
            return x.reshape(s, b - a).astype(np.float32) - means[k][a:b]

        # pass 2: per region, Gram over chunks -> eigenvectors -> modes written chunk by chunk
        region_docs = []
        for k, name in enumerate(reg.NAMES):
            gram = np.zeros((s, s), np.float64)
            for j in range(len(chunks[k])):
                gram += _gram(chunk(k, j))
            lam, V = np.linalg.eigh(gram)
            order = np.argsort(lam)[::-1]
            lam, V = lam[order], V[:, order]
            keep = min(s - 1, n_components or s - 1)
            ok = lam[:keep] > max(lam[0], 1e-30) * 1e-10
            lam, V = lam[:keep][ok], V[:, :keep][:, ok]
            # one std = X^T v / sqrt(S - 1) (the albedo model's convention)
            W = (V / np.sqrt(s - 1)).astype(np.float32)              # (S, K)
            path = tmp / f"basis_{name}.npy"
            with open(path, "wb") as f:
                np.lib.format.write_array_header_1_0(
                    f, {"descr": np.lib.format.dtype_to_descr(np.dtype(np.float16)), "fortran_order": False,
                        "shape": (sizes[k], len(lam))})
                for j in range(len(chunks[k])):
                    f.write(np.ascontiguousarray(chunk(k, j).T @ W, np.float16).tobytes())
            var = lam / (s - 1)
            region_docs.append({"name": name, "n_lo": int(len(index_lo[k])), "n_hi": int(len(index_hi[k])),
                                "n_components": int(len(lam)), "file": path.name, "std": np.sqrt(var).tolist(),
                                "explained_variance_ratio": (var / max(var.sum(), 1e-30)).tolist()})
        np.save(tmp / "mean.npy", np.concatenate(means))
        np.savez_compressed(tmp / "regions.npz", labels_lo=labels_lo, labels_hi=labels_hi)
        artefacts.write_image(tmp / "regions.png", reg.preview(labels_lo))
        bases = RegionalBases(lo, hi, list(reg.NAMES), labels_lo, labels_hi, index_lo, index_hi, means,
                              [np.load(tmp / d["file"], mmap_mode="r") for d in region_docs],
                              np.zeros((0, 0)), np.zeros(0))
        tv_matrix, tv_mean = tv_normal_matrix(bases)
        np.savez(tmp / "tv.npz", matrix=tv_matrix, mean=tv_mean)
        manifest = {
            "source": source,
            "model": {"name": model.manifest.get("name"), "n_vertices": int(model.n_vertices)},
            "resolution": {"lo": int(lo), "hi": int(hi)},
            "uv_tile": 0,
            "color": "linear sRGB primaries, diffuse albedo",
            "normal": "tangent space, x = +u tangent, y = +v bitangent (OpenGL 'Y+'), z = normal (the population's)",
            "texel_convention": "row 0 = v 1 (top); texel (r, c) centre at u = (c + 0.5) / R, v = 1 - (r + 0.5) / R",
            "sample_layout": "[albedo_lo (n_lo, 3) | albedo_hi (n_hi, 3) | normal_hi (n_hi, 3)] over the region's "
                             "texels in raster order; basis (D, K) float16, one std per mode",
            "regions": region_docs,
            "region_colours": {n: c.tolist() for n, c in zip(reg.NAMES, reg.COLOURS)},
            "files": {"mean": "mean.npy", "labels": "regions.npz", "preview": "regions.png", "tv": "tv.npz"},
        }
        artefacts.write_json(tmp / "texture-bases.json", manifest, FORMAT)
    return out / "texture-bases.json"


def build_from_dataset(model: MorphableModel, dataset: Path, out: Path, lo: int, hi: int,
                       n_components: int | None = None,
                       iterate: Callable[[list[int]], Iterable[int]] = iter) -> Path:
    """``build`` from a head-dataset folder (dataset.json with albedo and normal maps)."""
    doc = artefacts.read_json(dataset / "dataset.json")
    albedo = dataset_maps(dataset)
    normal = [dataset / s["normal"] for s in doc["subjects"]]
    missing = [p for p in normal if not p.is_file()]
    if missing:
        raise InputError(missing[0], f"normal map missing ({len(missing)} of {len(normal)} subjects)")
    if len(albedo) < 2:
        raise InputError(dataset, f"PCA needs at least two heads, the dataset has {len(albedo)}")
    n_vertices = doc.get("topology", {}).get("n_vertices")
    if n_vertices is not None and n_vertices != model.n_vertices:
        raise InputError(dataset, f"heads of {n_vertices} vertices, the model has {model.n_vertices}")
    source = {"dataset": str(dataset), "n_heads": len(albedo), "dataset_resolution": int(doc.get("resolution", 0)),
              "seed": doc.get("seed")}
    return build(model, albedo, normal, lo, hi, out, source, n_components, iterate)


def load(path: str | Path) -> RegionalBases:
    """Load a texture-bases package folder (modes memory-mapped read-only)."""
    root = Path(path)
    manifest = artefacts.read_json(root / "texture-bases.json", FORMAT)
    try:
        labels = np.load(root / manifest["files"]["labels"])
        labels_lo, labels_hi = labels["labels_lo"], labels["labels_hi"]
        mean_all = np.load(root / manifest["files"]["mean"])
        basis = [np.load(root / r["file"], mmap_mode="r") for r in manifest["regions"]]
        tv = np.load(root / manifest["files"]["tv"])
        tv_matrix, tv_mean = tv["matrix"], tv["mean"]
    except (OSError, KeyError, ValueError) as e:
        raise InputError(root, f"incomplete or corrupt texture-bases package ({e})") from None
    lo, hi = manifest["resolution"]["lo"], manifest["resolution"]["hi"]
    names = [r["name"] for r in manifest["regions"]]
    if labels_lo.shape != (lo, lo) or labels_hi.shape != (hi, hi):
        raise InputError(root, f"region labels {labels_lo.shape}, {labels_hi.shape} do not match lo {lo}, hi {hi}")
    index_lo, index_hi = sample_layout(labels_lo, labels_hi, len(names))
    sizes = [3 * len(a) + 6 * len(b) for a, b in zip(index_lo, index_hi)]
    if sum(sizes) != len(mean_all) or any(b.shape[0] != d for b, d in zip(basis, sizes)):
        raise InputError(root, "basis sizes do not match the region labels")
    if tv_matrix.shape != (sum(b.shape[1] for b in basis),) * 2:
        raise InputError(root, "tv.npz does not match the bases")
    means = np.split(mean_all, np.cumsum(sizes)[:-1])
    return RegionalBases(lo, hi, names, labels_lo, labels_hi, index_lo, index_hi, means, basis,
                         tv_matrix, tv_mean, manifest)
