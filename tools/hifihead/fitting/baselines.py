"""Baselines the fitting stages are judged against (issue 6, "Acceptance").

All three read a select-frames folder (views.json) and return a mesh in the front view's
upright camera frame (metres), the frame fit-init's ``mesh_front.ply`` is in, so that
``hifihead score geometry`` scores them the same way:

- ``mean_face``: the model's mean face, similarity-aligned (with scale) to the front view's
  face depth: weighted Umeyama on the depth-lifted landmarks, then robust similarity ICP of
  the face depth points onto the mean face. No identity fitting.
- ``oracle``: the same shape basis fitted directly to the ground-truth surface: closest points
  in both directions between the model's face region and the GT face (point-to-plane), ridge-
  regularised linear least squares for the identity coefficients jointly with a rigid pose,
  iterated. The representation limit of the basis (needs the capture's truth folder).
- ``nicp``: optimal-step non-rigid ICP (``register.nicp``) of the mean template's face region
  onto the fused depth of the selected views (each view's depth triangulated on its pixel grid
  and moved into the front frame with views.json's ``front_to_view``), started from the
  mean-face alignment, with the front view's lifted landmarks as the landmark term.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import artefacts
from ..capture.camera import Intrinsics, rotation_matrix
from ..errors import InputError
from ..geometry import vertex_normals
from ..model import package
from ..register import nicp as nicp_mod
from ..register import rigid
from ..register.surface import Surface, submesh
from . import landmarks as L
from . import surface_fit as SF
from . import depth_surface as DS
from .depth_surface import crop_near, depth_mesh, depth_points  # noqa: F401 (public here too)

VIEWS_FORMAT = "hifihead.views/1"
TRUTH_FORMAT = "hifihead.capture-truth/1"
REGION = SF.FACE_REGION


@dataclass
class Views:
    """The parts of a select-frames folder the baselines use."""

    root: Path
    doc: dict
    views: list[dict]
    front: int                   # index of the front view in ``views``

    @property
    def front_view(self) -> dict:
        return self.views[self.front]


@dataclass
class BaselineResult:
    vertices: np.ndarray          # (V, 3) front upright camera frame, metres
    triangles: np.ndarray         # (F, 3)
    model_to_front: np.ndarray    # (4, 4) similarity/rigid applied to the model (for nicp: the initial one)
    info: dict = field(default_factory=dict)   # kind-specific diagnostics (JSON-ready)
    coefficients: np.ndarray | None = None     # (K,) identity coefficients (oracle)


def load_views(views_dir: Path) -> Views:
    doc = artefacts.read_json(Path(views_dir) / "views.json", VIEWS_FORMAT)
    views = doc["views"]
    names = [v["group"] for v in views]
    if not views:
        raise InputError(Path(views_dir) / "views.json", "no views")
    return Views(Path(views_dir), doc, views, names.index("front") if "front" in names else 0)


# --- depth (fitting.depth_surface, on a select-frames folder) ---------------------------------

def read_depth(views: Views, view: dict) -> tuple[np.ndarray, Intrinsics]:
    """(H, W) float64 depth (0 = none) and its intrinsics."""
    return DS.read_depth(views.root, view)


# --- mean face ---------------------------------------------------------------------------------

def _landmark_similarity(view: dict, model: package.MorphableModel, vertices: np.ndarray) -> np.ndarray:
    """Weighted Umeyama (with scale) of the model's landmark points on ``vertices`` (N, 3) onto the
    view's depth-lifted landmarks (inner Multi-PIE + stable MediaPipe points)."""
    lm68 = np.asarray(model.vertex_sets["landmarks68"], np.int64)
    corr, _ = L.view_correspondences(view, lm68, model.triangles)
    if len(corr) < 6:
        raise InputError(None, f"view {view['group']}: only {len(corr)} landmarks with depth")
    src = L.points_on(vertices, corr.vertices, corr.bary)
    t = rigid.umeyama(src, corr.observed, corr.weight, scale=True)
    # one robust re-weighting: detections off by more than 3x the median residual count less
    r = np.linalg.norm(rigid.apply(t, src) - corr.observed, axis=1)
    w = corr.weight / (1.0 + (r / max(3.0 * float(np.median(r)), 1e-4)) ** 2)
    return rigid.umeyama(src, corr.observed, w, scale=True)


def align_mean_face(views: Views, model: package.MorphableModel, vertices: np.ndarray | None = None,
                    crop_m: float = 0.02, icp_max_distance: float = 0.01,
                    max_jump: float = 0.006) -> tuple[np.ndarray, dict]:
    """Similarity (4, 4) model -> front camera of the model shape ``vertices`` (default the mean)
    to the front view's face depth; and diagnostics.

    Landmark similarity first; then robust similarity ICP (point-to-plane) of the model's face
    region onto the front depth, triangulated on its pixel grid and cropped to within ``crop_m``
    of the placed face. Pairs on the depth surface's open boundary (silhouette, holes) do not
    count, so face vertices the sensor did not see do not pull.
    """
    V = np.asarray(model.mean if vertices is None else vertices, np.float64)
    view = views.front_view
    t_lm = _landmark_similarity(view, model, V)
    region, rtris = submesh(model.triangles, np.asarray(model.vertex_sets[REGION]), model.n_vertices)
    placed = rigid.apply(t_lm, V[region])
    depth, K = read_depth(views, view)
    dv, dt = DS.depth_mesh(depth, K, max_jump)
    dv, dt = DS.crop_near(dv, dt, Surface(placed, rtris), crop_m)
    if len(dt) < 100:
        raise InputError(views.root / view["depth"], f"only {len(dt)} depth triangles near the face")
    normals = vertex_normals(V[region], rtris)
    res = rigid.icp(V[region], normals, Surface(dv, dt), init=t_lm, scale=True, max_distance=icp_max_distance,
                    point_to_point_iterations=3)
    t = res.transform
    change = t @ np.linalg.inv(t_lm)
    info = {"landmark_similarity": t_lm.reshape(-1), "landmark_scale": rigid.scale_of(t_lm),
            "scale": rigid.scale_of(t), "icp_iterations": res.iterations, "icp_converged": res.converged,
            "icp_inlier_fraction": res.inlier_fraction, "icp_rms_mm": 1e3 * res.history[-1] if res.history else None,
            "depth_vertices": int(len(dv)),
            "icp_change_deg": rigid.rotation_angle_deg(change),
            "icp_change_at_face_mm": 1e3 * float(np.linalg.norm(rigid.apply(change, placed.mean(axis=0)[None])[0]
                                                                  - placed.mean(axis=0)))}
    return t, info


def mean_face(views: Views, model: package.MorphableModel) -> BaselineResult:
    t, info = align_mean_face(views, model)
    V = rigid.apply(t, model.mean)
    return BaselineResult(V, np.asarray(model.triangles), t, info)


# --- non-rigid ICP on the fused depth -----------------------------------------------------------

def fused_depth(views: Views, near: Surface, crop_m: float = 0.02, max_jump: float = 0.006
                ) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Every view's depth moved into the front frame with views.json's ``front_to_view``,
    cropped to within ``crop_m`` of ``near``: ``depth_surface.fused_depth``."""
    to_front = [np.linalg.inv(np.asarray(v.get("front_to_view", np.eye(4).ravel().tolist()), np.float64).reshape(4, 4))
                for v in views.views]
    return DS.fused_depth(views.root, views.views, to_front, near, crop_m, max_jump)


def nicp_baseline(views: Views, model: package.MorphableModel, schedule=nicp_mod.DEFAULT_SCHEDULE,
                  max_distance: float = 0.005, max_inner: int = 30) -> BaselineResult:
    """NICP of the mean face region onto the fused depth. max_distance: correspondences farther
    than this are rejected (the mean face starts within a few mm of the depth; a wider gate
    lets border vertices slide onto the cropped target and leave part of the face uncovered:
    on a ray-cast test head 10 mm left the true face 1.14 mm mean from the fit, 3 mm 0.58 mm)."""
    t, info = align_mean_face(views, model)
    region, rtris = submesh(model.triangles, np.asarray(model.vertex_sets[REGION]), model.n_vertices)
    placed = rigid.apply(t, model.mean)
    tv, tt, counts = fused_depth(views, Surface(placed[region], rtris))
    # landmark term: the front view's lifted inner Multi-PIE landmarks (fading out with beta)
    lm68 = np.asarray(model.vertex_sets["landmarks68"], np.int64)
    pts = views.front_view["multipie68"]["points3d"]
    ok = np.array([p is not None for p in pts]) & (np.arange(68) >= 17)
    remap = np.full(model.n_vertices, -1, np.int64)
    remap[region] = np.arange(len(region))
    ok &= remap[lm68] >= 0
    target_lm = np.array([pts[i] for i in np.flatnonzero(ok)], np.float64)
    res = nicp_mod.nicp(placed[region], rtris, tv, tt, template_landmarks=remap[lm68[ok]], target_landmarks=target_lm,
                        initial=np.eye(4), schedule=schedule, max_distance=max_distance, max_inner=max_inner)
    info = {"mean_face_alignment": info, "fused_depth": counts, "template_region": REGION,
            "template_vertices": int(len(region)), "landmarks": int(ok.sum()),
            "schedule": [list(s) for s in schedule], "max_inner": max_inner, "max_distance_m": max_distance,
            "inner_iterations": res.iterations,
            "factorisations": res.factorisations, "inlier_fraction": float(res.inliers.mean()),
            "residuals_mm": res.residuals}
    return BaselineResult(res.vertices, rtris, t, info)


# --- basis oracle --------------------------------------------------------------------------------

def truth_placement(truth_dir: Path, frame: int) -> tuple[dict, Path, np.ndarray]:
    """truth.json, its path, and the GT -> front upright camera 4x4 of capture frame ``frame``."""
    truth_dir = Path(truth_dir)
    path = truth_dir / "truth.json" if truth_dir.is_dir() else truth_dir
    truth = artefacts.read_json(path, TRUTH_FORMAT)
    frames = {int(f["index"]): f for f in truth["frames"]}
    if frame not in frames:
        raise InputError(path, f"no frame {frame} (the views come from another capture?)")
    up = np.eye(4)
    up[:3, :3] = rotation_matrix(int(truth["rotation_to_upright"]))
    return truth, path, up @ np.asarray(frames[frame]["model_to_camera"], np.float64).reshape(4, 4)


def oracle(views: Views, model: package.MorphableModel, truth_dir: Path, iterations: int = 30,
           sigma_m: float = 0.0005, max_distance: float = 0.01, n_components: int | None = None,
           tol: float = 1e-3, l1_delta_m: float = 1e-4, reverse_weight: float = 0.25) -> BaselineResult:
    """Fit the identity basis (and a rigid pose) to the GT face surface; mesh in the front frame.

    Cost: robust (IRLS, L1 beyond ``l1_delta_m``) point-to-plane residuals of the GT face
    vertices to the predicted surface, the statistic 'score geometry' reports, plus
    ``reverse_weight`` times those of the predicted face vertices to the GT face surface (so the
    fit cannot hang surface where the GT has none), plus sigma_m^2 ||c||^2 (ridge; c ~ N(0, 1)).
    A least-squares oracle would trade the mean for the few worst points (eye corners,
    nostrils); measured on the ffhq-uv head it scored 0.373 mm mean after ICP, this one less.
    Each iteration re-pairs closest points and solves the linearised problem in (c, small
    rotation, translation) jointly; stops when the mean GT -> prediction residual changes by
    less than ``tol`` (relative) or after ``iterations``.
    """
    truth, tpath, gt_to_front = truth_placement(truth_dir, int(views.front_view["frame"]))
    base = tpath.parent
    gt = artefacts.read_ply(base / truth["mesh"])
    gv, gf = np.asarray(gt["vertices"], np.float64), np.asarray(gt["faces"], np.int64)
    fv = artefacts.read_json(base / truth["face_vertices"])
    fv = np.asarray(fv if isinstance(fv, list) else fv.get("indices", fv.get("face_vertices")), np.int64)
    gidx, gtris = submesh(gf, fv, len(gv))
    G = gv[gidx]
    gt_surface = Surface(G, gtris)
    gt_normals = vertex_normals(G, gtris)
    gt_lm = np.asarray(truth["landmarks68"], np.float64)

    region, rtris = submesh(model.triangles, np.asarray(model.vertex_sets[REGION]), model.n_vertices)
    k = model.identity.shape[0] if n_components is None else min(n_components, model.identity.shape[0])
    mu = np.asarray(model.mean, np.float64)[region]
    lm68 = np.asarray(model.vertex_sets["landmarks68"], np.int64)
    remap = np.full(model.n_vertices, -1, np.int64)
    remap[region] = np.arange(len(region))
    inner = np.arange(17, 68)
    T0 = rigid.umeyama(mu[remap[lm68[inner]]], gt_lm[inner], scale=False)   # model -> GT frame
    res = SF.fit(mu, model.identity[:k][:, region], rtris, SF.Target(G, gt_normals, [gt_surface]), T0, np.zeros(k),
                 iterations=iterations, sigma_m=sigma_m, max_distance=max_distance, l1_delta_m=l1_delta_m,
                 reverse_weight=reverse_weight, tol=tol)
    c, T, history, it = res.coefficients, res.transform, res.history_mm, res.iterations - 1
    full = model.shape(c.astype(np.float32) if k == model.identity.shape[0] else
                       np.concatenate([c, np.zeros(model.identity.shape[0] - k)]).astype(np.float32))
    to_front = gt_to_front @ T
    info = {"truth": str(tpath), "iterations": it + 1, "mean_abs_mm_history": history, "sigma_m": sigma_m,
            "l1_delta_m": l1_delta_m, "reverse_weight": reverse_weight,
            "n_components": int(k), "pairs": {"pred_to_gt": res.pairs["model_to_data"],
                                              "gt_to_pred": res.pairs["data_to_model"]},
            "model_to_gt": T.reshape(-1)}
    return BaselineResult(rigid.apply(to_front, full), np.asarray(model.triangles), to_front, info, c)


# --- output -----------------------------------------------------------------------------------------

FORMAT = "hifihead.baseline/1"
KINDS = ("mean-face", "oracle", "nicp")


def run(kind: str, views_dir: Path, out: Path, model_dir: Path, truth_dir: Path | None = None) -> dict:
    """Compute one baseline and write OUT (mesh_front.ply + .json sidecar, baseline.json)."""
    import time
    t0 = time.perf_counter()
    views = load_views(views_dir)
    model = package.load(model_dir)
    if kind == "mean-face":
        res = mean_face(views, model)
    elif kind == "nicp":
        res = nicp_baseline(views, model)
    elif kind == "oracle":
        if truth_dir is None:
            raise InputError(None, "the oracle baseline needs --truth (the capture's truth folder)")
        res = oracle(views, model, truth_dir)
    else:
        raise InputError(None, f"unknown baseline {kind!r} (have {', '.join(KINDS)})")
    seconds = time.perf_counter() - t0
    front = views.front_view
    doc = {"kind": kind, "views": str(views_dir), "model": str(model_dir),
           "truth": None if truth_dir is None else str(truth_dir),
           "front": front["group"], "reference_frame": int(front["frame"]),
           "model_to_front": res.model_to_front.reshape(-1),
           "identity": None if res.coefficients is None else res.coefficients,
           "n_vertices": int(len(res.vertices)), "info": res.info,
           "files": {"mesh_front": "mesh_front.ply"}, "timings": {"total_s": seconds}}
    with artefacts.atomic_dir(out) as tmp:
        artefacts.write_ply(tmp / "mesh_front.ply", res.vertices, res.triangles)
        artefacts.write_json(tmp / "mesh_front.json", {"reference_frame": int(front["frame"]), "camera": "upright"})
        artefacts.write_json(tmp / "baseline.json", doc, FORMAT)
    return artefacts.read_json(out / "baseline.json")
