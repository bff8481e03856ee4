"""Metrical geometry score of a predicted head against ground truth (NoW-benchmark style).

Protocol (all lengths metres in, millimetres out):

1. Crop the GT mesh to its face region (the given vertex set; triangles with all three
   corners inside).
2. Bring the GT into the prediction's frame with the known 4x4 ``gt_to_pred`` (simulation
   knows the placement exactly) and measure, for every GT face vertex, the distance to the
   predicted SURFACE (point-to-triangle): the strict "before" score, no alignment at all.
3. Refine the placement by robust rigid ICP (point-to-plane, no scale) of the GT face points
   onto the prediction, starting from ``gt_to_pred``, and measure again: the "after" score,
   what is left once a small global pose error is forgiven (as NoW does after its rigid
   alignment).
4. The other direction too: area-uniform samples of the predicted surface (1 per mm^2),
   mapped into the GT frame, measured against the full GT surface; only samples whose closest
   GT point lies on a face triangle (not on an open GT boundary) and within
   ``max_pred_distance`` count, so spurious predicted surface over the face costs, while the
   back of a predicted head does not.
5. The same statistics per face region (score.regions: nose, mouth, eyes, forehead, cheeks,
   jaw from the GT landmarks); predicted samples take the region of their closest GT vertex.

``similarity=True`` (non-metric predictions): start from a Umeyama similarity on the landmarks
when predicted landmarks are given (else from a few robust Umeyama-on-closest-point steps), then
a scale-allowing ICP; distances are reported in GT units (prediction-frame distances divided by
the similarity's scale), so the score stays in millimetres of the true face.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..register import rigid
from ..geometry import vertex_normals
from ..register.surface import Surface, sample_surface, submesh
from . import regions

PRED_SAMPLES_PER_M2 = 1e6        # one predicted-surface sample per mm^2
MAX_PRED_DISTANCE = 0.03         # predicted samples farther than 30 mm from the GT are not "near the face"
ICP_MAX_DISTANCE = 0.02          # pairs farther than 20 mm never enter the ICP


@dataclass
class GeometryScore:
    """Everything the CLI writes: the report and the per-vertex maps of the GT face."""

    report: dict
    face_vertices: np.ndarray      # (K,) GT vertex indices of the scored face points
    face_points: np.ndarray        # (K, 3) GT face points, GT frame (m)
    face_triangles: np.ndarray     # (F', 3) into face_points
    error_before_mm: np.ndarray    # (K,)
    error_after_mm: np.ndarray     # (K,)
    region: np.ndarray             # (K,) index into regions.NAMES
    frame: np.ndarray              # (4, 4) GT frame -> face-aligned frame (for renderings)


def stats(values_mm: np.ndarray) -> dict | None:
    """{n, median, mean, std, p90, max} of distances (M,) in mm; None when empty."""
    v = np.asarray(values_mm, np.float64)
    if len(v) == 0:
        return None
    return {"n": int(len(v)), "median": float(np.median(v)), "mean": float(v.mean()), "std": float(v.std()),
            "p90": float(np.percentile(v, 90)), "max": float(v.max())}


def score(pred_vertices: np.ndarray, pred_triangles: np.ndarray,
          gt_vertices: np.ndarray, gt_triangles: np.ndarray,
          face_vertices: np.ndarray, gt_landmarks: np.ndarray,
          gt_to_pred: np.ndarray | None = None, similarity: bool = False,
          pred_landmarks: np.ndarray | None = None, max_pred_distance: float = MAX_PRED_DISTANCE,
          seed: int = 0) -> GeometryScore:
    """Score a predicted mesh against a GT mesh's face region.

    pred_vertices (P, 3), pred_triangles (Fp, 3): the prediction, any topology, its own frame (m).
    gt_vertices (N, 3), gt_triangles (F, 3): GT mesh in GT coordinates (m).
    face_vertices (K,): GT vertex indices of the face region; gt_landmarks (68, 3) GT frame.
    gt_to_pred (4, 4): GT frame -> prediction frame (identity when None).
    pred_landmarks (68, 3): optional, prediction frame; only used with similarity=True.
    """
    gt_v = np.asarray(gt_vertices, np.float64)
    gt_t = np.asarray(gt_triangles, np.int64)
    t0 = np.eye(4) if gt_to_pred is None else np.asarray(gt_to_pred, np.float64)
    face_idx, face_tri = submesh(gt_t, np.asarray(face_vertices, np.int64), len(gt_v))
    pts = gt_v[face_idx]
    nrm = vertex_normals(gt_v, gt_t)[face_idx]      # from the full mesh: sound at the crop border
    pred = Surface(pred_vertices, pred_triangles)
    gt_full = Surface(gt_v, gt_t)
    lm = np.asarray(gt_landmarks, np.float64)
    label = regions.label(pts, lm)

    # --- alignment ------------------------------------------------------------------------
    start = t0
    if similarity and pred_landmarks is not None:
        start = rigid.umeyama(rigid.apply(t0, lm), np.asarray(pred_landmarks, np.float64), scale=True) @ t0
    res = rigid.icp(pts, nrm, pred, init=start, scale=similarity, max_distance=ICP_MAX_DISTANCE,
                    point_to_point_iterations=8 if similarity and pred_landmarks is None else 0)
    t1 = res.transform

    # --- distances ------------------------------------------------------------------------
    face_mask = np.zeros(len(gt_v), bool)
    face_mask[face_idx] = True
    face_tri_mask = face_mask[gt_t].all(axis=1)
    vertex_label = np.full(len(gt_v), -1, np.int64)
    vertex_label[face_idx] = label
    samples, _ = sample_surface(pred.vertices, pred.triangles, PRED_SAMPLES_PER_M2, seed=seed)

    results = {}
    per_vertex = {}
    for stage, t in (("before", t0), ("after", t1)):
        s = rigid.scale_of(t)
        d_gt = pred.closest(rigid.apply(t, pts)).distance / s * 1e3
        per_vertex[stage] = d_gt
        c = gt_full.closest(rigid.apply(np.linalg.inv(t), samples))
        near = face_tri_mask[c.triangle] & ~c.on_boundary
        counted = near & (c.distance <= max_pred_distance)
        d_pred = c.distance[counted] * 1e3
        corner = gt_t[c.triangle[counted], np.argmax(c.bary[counted], axis=1)]
        pred_label = vertex_label[corner]
        results[stage] = {
            "gt_to_pred": stats(d_gt),
            "pred_to_gt": stats(d_pred),
            "pred_to_gt_far": int((near & ~counted).sum()),
            "regions": {name: {"gt_to_pred": stats(d_gt[label == k]),
                               "pred_to_gt": stats(d_pred[pred_label == k])}
                        for k, name in enumerate(regions.NAMES)},
        }

    delta = t1 @ np.linalg.inv(t0)
    report = {
        "mode": "similarity" if similarity else "rigid",
        "units": "mm",
        "n_gt_face_vertices": int(len(face_idx)),
        "n_pred_samples": int(len(samples)),
        "alignment": {
            "initial_gt_to_pred": t0.ravel().tolist(),
            "final_gt_to_pred": t1.ravel().tolist(),
            "icp_iterations": res.iterations,
            "icp_converged": res.converged,
            "icp_inlier_fraction": res.inlier_fraction,
            "correction_rotation_deg": rigid.rotation_angle_deg(delta),
            # how far the correction moves the GT face centroid
            "correction_translation_mm": float(np.linalg.norm(
                rigid.apply(t1, pts.mean(axis=0, keepdims=True)) - rigid.apply(t0, pts.mean(axis=0, keepdims=True))) * 1e3),
            "scale": rigid.scale_of(t1),
            "used_pred_landmarks": bool(similarity and pred_landmarks is not None),
        },
        "results": results,
        "regions": {
            "names": list(regions.NAMES),
            "definition": regions.DEFINITION,
            "gt_vertex_counts": {name: int((label == k).sum()) for k, name in enumerate(regions.NAMES)},
        },
        "protocol": {
            "gt_to_pred": "distance of every GT face vertex to the predicted surface (point-to-triangle)",
            "pred_to_gt": (f"area-uniform samples of the predicted surface ({PRED_SAMPLES_PER_M2 * 1e-6:g}/mm^2) to the "
                           "full GT surface, counted when the closest GT point is on a face triangle, not on an open "
                           f"GT boundary, and within {max_pred_distance * 1e3:g} mm (the rest within the face are "
                           "pred_to_gt_far)"),
            "before": "GT placed by the given gt_to_pred transform, no alignment",
            "after": ("after robust ICP (point-to-plane, Tukey weights, pairs rejected beyond "
                      f"{ICP_MAX_DISTANCE * 1e3:g} mm, normals > 60 deg apart or on the prediction's boundary)"
                      + (", similarity (scale allowed); distances in GT units" if similarity else ", rigid, no scale")),
        },
    }
    return GeometryScore(report, face_idx, pts, face_tri, per_vertex["before"], per_vertex["after"], label,
                         regions.face_frame(lm))
