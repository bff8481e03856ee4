"""``hifihead rig``: read a completed head folder, build its ARKit rig, measure it, write it.

Output folder (``data_schema/rig.v2.schema.json``): rig.json (``hifihead.rig/2``),
neutral.ply (= head.ply), targets.npy (52, N, 3) float32. The textures are head-textures'
(the export joins them), so the rig runs beside regional-fit and refine-maps.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .. import artefacts
from ..errors import InputError
from ..head import HEAD_FORMAT
from ..model import package
from . import arkit
from .anatomy import SIDES, anatomy
from .build import build
from .evaluate import rig_metrics
from .measures import sphere_fit

FORMAT = "hifihead.rig/2"
# Chosen by scripts/eval_rig.py (docs/rig.md): see the numbers there.
DEFAULT_METHOD = "additive"


def _vec(doc: dict, *keys) -> np.ndarray | None:
    for k in keys:
        doc = doc.get(k) if isinstance(doc, dict) else None
    if doc is None:
        return None
    a = np.asarray(doc, np.float64)
    return a if a.shape == (3,) and np.isfinite(a).all() else None


def read_head(head_dir: Path, n_vertices: int) -> tuple[dict, np.ndarray]:
    """head.json (checked: format, reference) and head.ply's vertices (n_vertices, 3)."""
    if not head_dir.is_dir():
        raise InputError(head_dir, "head folder not found (run 'hifihead complete-head' first)")
    doc = artefacts.read_json(head_dir / "head.json")
    if doc.get("format") != HEAD_FORMAT:
        raise InputError(head_dir / "head.json", f"format is {doc.get('format')!r}, expected {HEAD_FORMAT!r}")
    if "reference" not in doc:
        raise InputError(head_dir / "head.json", "no 'reference'")
    v = artefacts.read_ply(head_dir / "head.ply")["vertices"].astype(np.float64)
    if len(v) != n_vertices:
        raise InputError(head_dir / "head.ply", f"{len(v)} vertices; the model topology has {n_vertices}")
    if not np.isfinite(v).all():
        raise InputError(head_dir / "head.ply", "vertices are not finite")
    return doc, v


def check_model(model: package.MorphableModel, model_dir: Path) -> None:
    """The rig needs ICT's topology and expression names."""
    needed = {n for s in arkit.name_table().values() if s.ict for n in s.ict} | set(arkit.JAW_SHAPES)
    missing = sorted(needed - set(model.expression_names))
    if missing:
        raise InputError(model_dir, f"model has no expression shapes {missing[:4]}: not ICT's topology")
    if not {"teeth", "gums_tongue", "eyeball_left", "eyeball_right", "face"} <= set(model.part_names):
        raise InputError(model_dir, "model lacks the eye, teeth or gums parts of ICT's topology")


def run(head_dir: Path, out: Path, model_dir: Path, method: str = DEFAULT_METHOD) -> dict:
    """Build and write the rig; returns rig.json's document."""
    t0 = time.perf_counter()
    timings = {}
    model = package.load(model_dir)
    check_model(model, model_dir)
    doc, neutral = read_head(Path(head_dir), model.n_vertices)
    anat = anatomy(model)
    centres = {}
    for side in SIDES:
        c = _vec(doc, "parts", f"eyeball_{side}", "centre")
        centres[side] = c if c is not None else sphere_fit(neutral[anat.eyeball[side]])[0]
    pivot = _vec(doc, "parts", "teeth_lower", "pivot")
    timings["read_s"] = time.perf_counter() - t0

    t = time.perf_counter()
    rig = build(model, neutral, method, centres, pivot)
    timings["build_s"] = time.perf_counter() - t
    t = time.perf_counter()
    metrics = rig_metrics(model, rig, neutral)
    metrics["overclose"] = rig.lid_scale
    timings["metrics_s"] = time.perf_counter() - t

    t = time.perf_counter()
    with artefacts.atomic_dir(out) as tmp:
        artefacts.write_ply(tmp / "neutral.ply", neutral, model.triangles)
        np.save(tmp / "targets.npy", rig.targets)
        timings["write_s"] = time.perf_counter() - t
        timings["total_s"] = time.perf_counter() - t0
        rdoc = {
            "head": str(head_dir), "model": str(model_dir), "method": method,
            "targets": list(arkit.ARKIT_NAMES),
            "name_table": arkit.table_document(rig.table),
            "eye_centres": {s: centres[s].tolist() for s in SIDES},
            "gaze_deg": rig.gaze_deg,
            "jaw_pivot": rig.jaw_pivot.tolist(), "jaw_pivot_source": rig.jaw_pivot_source,
            "reference": doc["reference"],
            "files": {"neutral": "neutral.ply", "targets": "targets.npy"},
            "metrics": metrics, "notes": rig.notes, "timings": timings,
        }
        artefacts.write_json(tmp / "rig.json", rdoc, FORMAT)
    return rdoc
