"""``build-3dmm`` without the command line: sources in, augmented shape basis package out.

The new basis covers the face region (the package's ``face_A`` region, the narrow face) only;
it keeps the full vertex count N with zero offsets elsewhere, so it is a drop-in replacement
for a package's ``identity.npy``. Outside the face the new mean is the sources' mean.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from .. import artefacts
from ..errors import InputError
from ..model.package import MorphableModel
from . import generate as gen
from . import iterative

LOG_FORMAT = "hifihead.build-3dmm-log/1"
LOG_FILE = "build-3dmm-log.json"
FACE_REGION = "face_A"


@dataclass(frozen=True)
class Settings:
    n_generated: int = 100_000
    seed: int = 0
    test_size: int = 1000
    add: int = 25
    variance: float = 0.999
    max_components: int = 500
    threshold_mm: float = 0.5
    max_inner: int = 20
    max_outer: int | None = None
    held_out: int = 200          # generated models beyond n_generated, for the evaluation
    extend_c: str = "off"        # off: modes zero outside face_A; harmonic: every mode (and the
                                 # mean's change) carried over intermediate_C to zero at back_head_B
                                 # (extend_over_c; through the fits it fixes the border band but
                                 # not the lips: docs/build-3dmm.md, hence off)


def source_meshes(dataset: Path) -> list[Path]:
    """Mesh paths of a source folder: DATASET/dataset.json's subjects (``synth heads``),
    else every *.ply below DATASET, sorted."""
    index = dataset / "dataset.json"
    if index.exists():
        doc = artefacts.read_json(index, "hifihead.head-dataset/1")
        return [dataset / s["mesh"] for s in sorted(doc["subjects"], key=lambda s: s["index"])]
    paths = sorted(dataset.rglob("*.ply"))
    if not paths:
        raise InputError(dataset, "no dataset.json and no .ply meshes found")
    return paths


def load_sources(paths: list[Path], n_vertices: int, progress=lambda it, **kw: it) -> np.ndarray:
    """(S, N, 3) float64 vertices of aligned meshes in the model's topology."""
    out = []
    for p in progress(paths, desc="reading sources", total=len(paths)):
        v = artefacts.read_ply(p)["vertices"]
        if len(v) != n_vertices:
            raise InputError(p, f"has {len(v)} vertices, the model topology has {n_vertices}")
        out.append(v.astype(np.float64))
    if len(out) < 2:
        raise InputError(paths[0] if paths else None, "need at least two source meshes")
    return np.stack(out)


def face_set(model: MorphableModel, sources: np.ndarray) -> tuple[gen.FaceSet, np.ndarray]:
    """The generator's face-region data and the face vertex indices (V,) into 0..N-1."""
    face = model.regions[FACE_REGION]
    return (gen.face_set(sources, face, model.regions, model.symmetry, model.triangles),
            np.flatnonzero(face > 0.5))


def run(model: MorphableModel, sources: np.ndarray, settings: Settings,
        report: Callable[[dict[str, Any]], None] | None = None) -> tuple[iterative.Result, dict[str, Any]]:
    """Algorithm 1 over the generated set 0..n_generated-1; returns the result and an
    evaluation on ``held_out`` unseen generated models (the new basis against PCA of the
    sources, per component count)."""
    faces, _ = face_set(model, sources)
    seed = settings.seed

    def models(indices):
        return gen.generate_batch(faces, indices, seed)

    result = iterative.construct(
        faces.sources, models, settings.n_generated, lambda i: i ^ 1, seed=seed,
        test_size=min(settings.test_size, settings.n_generated), add=settings.add,
        variance=settings.variance, max_components=settings.max_components,
        threshold=settings.threshold_mm * 1e-3, max_inner=settings.max_inner,
        max_outer=settings.max_outer, report=report)
    evaluation: dict[str, Any] = {"held_out": settings.held_out}
    if settings.held_out:
        held = models(range(settings.n_generated, settings.n_generated + settings.held_out))
        base = iterative.pca_sources(faces.sources, settings.variance)
        ks = sorted({k for k in (1, 5, 10, 20, 50, 100, 200, 500) if k < result.basis.k}
                    | {base.k, result.basis.k})
        evaluation["mean_error_mm"] = {
            "sources_pca": {str(k): e * 1e3 for k, e in iterative.error_curve(base, held, ks).items()},
            "augmented": {str(k): e * 1e3 for k, e in iterative.error_curve(result.basis, held, ks).items()},
        }
        evaluation["sources_pca_components"] = base.k
    return result, evaluation


def extend_over_c(model: MorphableModel, fields: np.ndarray) -> np.ndarray:
    """(M, N, 3) values on the skin of intermediate_C outside face_A (zero elsewhere) that carry
    each field of ``fields`` (M, N, 3; its face_A values count) over C: the biharmonic
    extension (min |L x|^2, uniform graph Laplacian of the skin) with the fields fixed on face_A
    and zero on back_head_B, so value and slope continue across face_A's border."""
    from ..head.complete import biharmonic_extension, graph_laplacian

    r = model.regions
    skin_t = np.isin(model.triangle_part, [model.part_names.index(p) for p in ("face", "head_neck")])
    tris = np.asarray(model.triangles, np.int64)[skin_t]
    on_skin = np.zeros(model.n_vertices, bool)
    on_skin[tris.ravel()] = True
    a = (np.asarray(r[FACE_REGION]) > 0.5) & on_skin
    b = (np.asarray(r["back_head_B"]) > 0) & on_skin & ~a
    c = on_skin & ~a & ~b
    known, unknown = np.flatnonzero(a | b), np.flatnonzero(c)
    m = len(fields)
    values = np.where(b[known][None, :, None], 0.0, np.asarray(fields, np.float64)[:, known])
    x = biharmonic_extension(graph_laplacian(tris, model.n_vertices), known,
                             values.transpose(1, 0, 2).reshape(len(known), -1), unknown)
    out = np.zeros((m, model.n_vertices, 3))
    out[:, unknown] = x.reshape(len(unknown), m, 3).transpose(1, 0, 2)
    return out


def package_model(model: MorphableModel, sources: np.ndarray, basis: iterative.Basis,
                  dataset: Path, settings: Settings) -> MorphableModel:
    """A copy of ``model`` with the new mean and identity basis (K, N, 3), zero outside the
    face region; expressions, topology, regions and symmetry are the model's."""
    _, face = face_set(model, sources)
    n = model.n_vertices
    mean = sources.mean(axis=0)
    mean[face] = basis.mean.reshape(-1, 3)
    identity = np.zeros((basis.k, n, 3), np.float32)
    identity[:, face] = basis.scaled(len(face))
    if settings.extend_c not in ("off", "harmonic"):
        raise ValueError(f"extend_c: expected off or harmonic, got {settings.extend_c!r}")
    if settings.extend_c == "harmonic":
        change = np.zeros((1, n, 3))
        change[0, face] = basis.mean.reshape(-1, 3) - sources.mean(axis=0)[face]
        ext = extend_over_c(model, np.concatenate([change, identity]))
        mean, identity = mean + ext[0], identity + ext[1:].astype(np.float32)
    manifest = json.loads(json.dumps(model.manifest))
    manifest["name"] = f"{model.manifest.get('name', 'model')}-augmented"
    manifest["source"] = {"kind": "hifihead-build-3dmm", "path": str(dataset), "sha256": None}
    manifest["identity"] = {
        "file": "identity.npy", "count": basis.k,
        "coefficients": "standard normal: each mode is one standard deviation",
        "region": f"'{FACE_REGION}' ({len(face)} vertices); " + (
            f"carried over intermediate_C to zero at back_head_B ({settings.extend_c})" if settings.extend_c != "off"
            else "zero offsets at the other vertices"),
    }
    manifest["augmentation"] = {"log": LOG_FILE, "base_model": model.manifest.get("name"),
                                "settings": asdict(settings)}
    return replace(model, mean=mean.astype(np.float32), identity=identity,
                   expressions=np.asarray(model.expressions), manifest=manifest)


def log_document(dataset: Path, model_dir: Path, n_sources: int, n_face: int, settings: Settings,
                 result: iterative.Result, evaluation: dict[str, Any]) -> dict[str, Any]:
    """The build-3dmm-log/1 JSON document."""
    return {
        "format": LOG_FORMAT, "dataset": str(dataset), "model": str(model_dir),
        "n_sources": n_sources, "face_region": FACE_REGION, "n_face_vertices": n_face,
        "settings": asdict(settings),
        "error": "mean per-vertex distance after least-squares projection onto the basis, mm",
        "result": {"components": result.basis.k, "set_size": result.set_size,
                   "iterations": len(result.log),
                   "outer_iterations": len({e["outer"] for e in result.log}),
                   "converged_outer": result.converged_outer},
        "evaluation": evaluation,
        "iterations": result.log,
    }


def partial_log(dataset: Path, model_dir: Path, n_sources: int, n_face: int, settings: Settings,
                entries: list[dict[str, Any]]) -> dict[str, Any]:
    """The log while the construction runs: the iterations so far, no evaluation yet."""
    so_far = iterative.Result(basis=iterative.Basis(np.zeros(0), np.zeros((entries[-1]["components"], 0)),
                                                    np.zeros(0)),
                              log=entries, set_size=entries[-1]["set_size_after"])
    return log_document(dataset, model_dir, n_sources, n_face, settings, so_far, {"held_out": 0})
