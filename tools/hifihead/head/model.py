"""The head model: plain PCA over regions B u C (back head + intermediate) of a population's
full heads, plus UV-tile templates for the parts the face map does not cover.

Layout of a head-model folder (schema ``data_schema/head-model.v1.schema.json``)::

    models/head/
      head-model.json   manifest: source population, counts, variance, files
      shape.npz         vertices (M,) int32 into the model topology (B u C), mean (M, 3)
                        float32 metres, basis (K, M, 3) float32 (one standard deviation per
                        mode), variance (K,)
      templates.npz     per tile k (1..6): tile<k> (R, R, 3) float32 linear albedo, and
                        tile6_alpha (R, R) float32 lash coverage; the UV rasterisations of
                        ``textures.uv_tables`` (topology only, stored to save their time)

The paper builds it from its 200 scanned heads; here from ``hifihead synth heads``
(population meshes are full heads in the model's topology, so no registration is needed).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import artefacts
from ..errors import InputError
from ..albedo.model import DATASET_FORMAT, pca as albedo_pca
from ..model.package import MorphableModel
from .templates import TILES, build_templates

FORMAT = "hifihead.head-model/1"


@dataclass
class HeadModel:
    """vertices: (M,) int32 model-vertex ids of B u C; mean: (M, 3) float64 metres;
    basis: (K, M, 3) float64, metres per unit coefficient (coefficients ~ N(0, 1));
    variance: (K,) explained variance per mode (m^2 summed over coordinates);
    templates: tile -> (R, R, 3) float32 linear albedo (tile 6 also has 'tile6_alpha')."""

    vertices: np.ndarray
    mean: np.ndarray
    basis: np.ndarray
    variance: np.ndarray
    templates: dict[str, np.ndarray]
    manifest: dict[str, Any]

    @property
    def n_components(self) -> int:
        return len(self.basis)


def region_vertices(model: MorphableModel) -> np.ndarray:
    """(M,) sorted ids of the vertices of regions B u C (weight > 0)."""
    return np.flatnonzero((model.regions["back_head_B"] > 0) | (model.regions["intermediate_C"] > 0)).astype(np.int32)


def build(model: MorphableModel, dataset: Path, components: int | None = None,
          template_resolution: int = 512, seed: int = 0) -> HeadModel:
    """PCA of regions B u C of every subject mesh of a head dataset (dataset.json, format
    head-dataset/1, meshes in the model's topology) and the tile templates."""
    doc = artefacts.read_json(dataset / "dataset.json", DATASET_FORMAT)
    subjects = doc["subjects"]
    if len(subjects) < 2:
        raise InputError(dataset, f"PCA needs at least two heads, the dataset has {len(subjects)}")
    idx = region_vertices(model)
    shapes = []
    for s in subjects:
        v = artefacts.read_ply(dataset / s["mesh"])["vertices"]
        if len(v) != model.n_vertices:
            raise InputError(dataset / s["mesh"], f"{len(v)} vertices, the model package has {model.n_vertices}")
        shapes.append(v[idx])
    data = np.stack(shapes).reshape(len(shapes), -1).astype(np.float32)
    mean, basis, var = albedo_pca(data, components, overwrite=True)
    templates = build_templates(model, dataset, [s["path"] for s in subjects], template_resolution, seed)
    manifest = {
        "source": {"dataset": str(dataset), "n_heads": len(subjects), "model": doc.get("model")},
        "topology": {"n_vertices": model.n_vertices, "region": "back_head_B | intermediate_C",
                     "n_region_vertices": len(idx)},
        "n_components": len(basis),
        "variance_m2": [float(x) for x in var],
        "templates": {"resolution": template_resolution, "tiles": [int(t) for t in TILES], "seed": seed},
        "files": {"shape": "shape.npz", "templates": "templates.npz"},
    }
    return HeadModel(vertices=idx.astype(np.int64), mean=mean.reshape(-1, 3).astype(np.float64),
                     basis=basis.reshape(len(basis), -1, 3).astype(np.float64), variance=np.asarray(var),
                     templates=templates, manifest=manifest)


def save(out: Path, head: HeadModel) -> Path:
    with artefacts.atomic_dir(out) as tmp:
        # uncompressed: decompressing took half a second of every complete-head run
        np.savez(tmp / "shape.npz", vertices=head.vertices, mean=head.mean.astype(np.float32),
                            basis=head.basis.astype(np.float32), variance=head.variance)
        np.savez(tmp / "templates.npz", **head.templates)
        artefacts.write_json(tmp / "head-model.json", head.manifest, FORMAT)
    return out / "head-model.json"


def load(root: str | Path, model: MorphableModel | None = None, templates: bool = True) -> HeadModel:
    """Load a head-model folder; with ``model``, check it was built on that topology;
    ``templates=False`` leaves the tile templates unread (``templates`` is then empty)."""
    root = Path(root)
    manifest = artefacts.read_json(root / "head-model.json", FORMAT)
    try:
        s = np.load(root / "shape.npz")
        t = np.load(root / "templates.npz") if templates else None
        head = HeadModel(vertices=s["vertices"].astype(np.int64), mean=s["mean"].astype(np.float64),
                         basis=s["basis"].astype(np.float64), variance=s["variance"],
                         templates={k: t[k] for k in t.files} if t is not None else {}, manifest=manifest)
    except (OSError, KeyError, ValueError) as e:
        raise InputError(root, f"incomplete or corrupt head model ({e})") from None
    if model is not None:
        if int(manifest["topology"]["n_vertices"]) != model.n_vertices or not np.array_equal(
                head.vertices, region_vertices(model)):
            raise InputError(root, f"head model built for another topology ({manifest['topology']['n_vertices']} "
                                   f"vertices) than the model package ({model.n_vertices})")
    return head
