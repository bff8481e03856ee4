"""``hifihead score ...``: accuracy of a result against simulated-capture ground truth."""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from .. import artefacts
from ..errors import InputError

from ..score.inputs import (read_landmarks, read_matrix, read_mesh, read_sidecar, read_truth,
                            read_vertex_indices)

GEOMETRY_FORMAT = "hifihead.geometry-score/1"
TEXTURE_FORMAT = "hifihead.texture-score/1"


@click.group()
def score() -> None:
    """Score results against ground truth (geometry in mm, UV albedo)."""


# --- geometry ---------------------------------------------------------------------------------

@score.command("geometry")
@click.argument("pred", type=click.Path(path_type=Path))
@click.option("--truth", "truth_dir", type=click.Path(path_type=Path),
              help="Truth folder of a simulated capture (its truth.json, schema capture-truth.v1).")
@click.option("--frame", type=int, default=None,
              help="Frame index (frames[].index in truth.json) whose model_to_camera places the GT in the "
                   "prediction's frame. Default: the prediction sidecar's reference_frame, else 0.")
@click.option("--camera", type=click.Choice(["stored", "upright"]), default=None,
              help="Prediction in the camera frame of the frames as stored, or turned upright by "
                   "rotation_to_upright. Default: the sidecar's camera, else stored.")
@click.option("--gt", type=click.Path(path_type=Path), help="Generic form: GT mesh (PLY, metres, triangles).")
@click.option("--gt-face-vertices", type=click.Path(path_type=Path),
              help="Generic form: JSON list of GT vertex indices of the face region.")
@click.option("--gt-landmarks", type=click.Path(path_type=Path),
              help="Generic form: JSON list of the 68 Multi-PIE landmarks [x, y, z] of the GT (GT frame, m).")
@click.option("--gt-to-pred", type=click.Path(path_type=Path),
              help="Generic form: JSON 4x4 (16 numbers row-major, or 4 rows) GT frame -> prediction frame. "
                   "Default: identity.")
@click.option("--similarity", is_flag=True,
              help="Non-metric prediction: allow a uniform scale (Umeyama + scale-allowing ICP); "
                   "distances reported in GT units.")
@click.option("--pred-landmarks", type=click.Path(path_type=Path),
              help="With --similarity: the prediction's 68 landmarks (JSON, prediction frame) for the "
                   "initial Umeyama alignment.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Folder to write (replaced if present).")
def geometry(pred: Path, truth_dir: Path | None, frame: int | None, camera: str | None, gt: Path | None,
             gt_face_vertices: Path | None, gt_landmarks: Path | None, gt_to_pred: Path | None,
             similarity: bool, pred_landmarks: Path | None, out: Path) -> None:
    """Score the predicted mesh PRED against ground-truth geometry (NoW-style, mm).

    PRED: PLY triangle mesh, metres, any topology, in the reference view's camera frame (a
    sidecar PRED.json beside it may name "reference_frame" and "camera": stored|upright).
    Ground truth either from --truth (truth.json: mesh, face_vertices, landmarks68 and the
    frame's model_to_camera) or from --gt, --gt-face-vertices, --gt-landmarks [--gt-to-pred].

    Distances from every GT face vertex to the predicted surface (point-to-triangle) with
    the known placement ("before"), then after a robust rigid ICP ("after"); also predicted
    surface -> GT, and per region (nose, mouth, eyes, forehead, cheeks, jaw).

    OUT gets geometry-score.json (schema data_schema/geometry-score.v1.schema.json),
    error_map.ply (GT face, GT frame, colours = after-ICP error on turbo 0-5 mm; vertex
    attributes error_mm, error_before_mm, region) and error_map.png (frontal before/after).
    """
    from ..capture.camera import rotation_matrix
    from ..score import geometry as geo
    from ..score import regions, render

    if (truth_dir is None) == (gt is None):
        raise click.UsageError("give either --truth or --gt (with --gt-face-vertices and --gt-landmarks)")
    if pred_landmarks is not None and not similarity:
        raise click.UsageError("--pred-landmarks is only used with --similarity")
    pv, pf = read_mesh(pred, "predicted")
    side = read_sidecar(pred)
    source: dict = {"prediction": str(pred)}
    if truth_dir is not None:
        if gt_face_vertices or gt_landmarks or gt_to_pred:
            raise click.UsageError("--gt-face-vertices/--gt-landmarks/--gt-to-pred go with --gt, not --truth")
        truth, truth_path = read_truth(truth_dir)
        base = truth_path.parent
        gv, gf = read_mesh(base / truth["mesh"], "ground-truth")
        face = read_vertex_indices(base / truth["face_vertices"], len(gv))
        lm = read_landmarks(truth["landmarks68"], truth_path)
        if frame is None:
            frame = int(side.get("reference_frame", side.get("frame", 0)))
        frames = {int(f["index"]): f for f in truth["frames"]}
        if frame not in frames:
            raise InputError(truth_path, f"no frame with index {frame} (have {min(frames)}-{max(frames)})")
        t0 = read_matrix(frames[frame]["model_to_camera"], truth_path)
        camera = camera or side.get("camera", "stored")
        if camera == "upright":
            up = np.eye(4)
            up[:3, :3] = rotation_matrix(int(truth["rotation_to_upright"]))
            t0 = up @ t0
        source.update(truth=str(truth_path), gt_mesh=str(base / truth["mesh"]), frame=frame, camera=camera)
    else:
        if gt_face_vertices is None or gt_landmarks is None:
            raise click.UsageError("--gt needs --gt-face-vertices and --gt-landmarks")
        gv, gf = read_mesh(gt, "ground-truth")
        face = read_vertex_indices(gt_face_vertices, len(gv))
        lm = read_landmarks(artefacts.read_json(gt_landmarks), gt_landmarks)
        t0 = np.eye(4) if gt_to_pred is None else read_matrix(artefacts.read_json(gt_to_pred), gt_to_pred)
        source.update(gt_mesh=str(gt), gt_face_vertices=str(gt_face_vertices), gt_landmarks=str(gt_landmarks),
                      gt_to_pred=None if gt_to_pred is None else str(gt_to_pred))
    plm = None if pred_landmarks is None else read_landmarks(artefacts.read_json(pred_landmarks), pred_landmarks)

    result = geo.score(pv, pf, gv, gf, face, lm, gt_to_pred=t0, similarity=similarity, pred_landmarks=plm)
    report = {"inputs": source, **result.report,
              "error_map": {"ply": "error_map.ply", "png": "error_map.png", "colour_map": render.CMAP,
                            "min_mm": render.VMIN_MM, "max_mm": render.VMAX_MM, "values": "after-ICP gt_to_pred"}}
    frontal = result.face_points @ result.frame[:3, :3].T + result.frame[:3, 3]
    after = result.report["results"]["after"]["gt_to_pred"]
    before = result.report["results"]["before"]["gt_to_pred"]
    png = render.error_map_image(frontal, result.face_triangles, [
        (f"before ICP: median {before['median']:.2f}, mean {before['mean']:.2f} mm", result.error_before_mm),
        (f"after ICP: median {after['median']:.2f}, mean {after['mean']:.2f} mm", result.error_after_mm)])
    with artefacts.atomic_dir(out) as tmp:
        artefacts.write_ply(tmp / "error_map.ply", result.face_points, result.face_triangles,
                            colors=render.colours(result.error_after_mm),
                            vertex_attributes={"error_mm": result.error_after_mm,
                                               "error_before_mm": result.error_before_mm,
                                               "region": result.region.astype(np.float32)})
        artefacts.write_image(tmp / "error_map.png", png)
        report["regions"]["ply_region_index"] = {name: k for k, name in enumerate(regions.NAMES)}
        artefacts.write_json(tmp / "geometry-score.json", report, GEOMETRY_FORMAT)
    if not result.report["alignment"]["icp_converged"]:
        click.echo(f"warning: ICP did not converge in {result.report['alignment']['icp_iterations']} iterations; "
                   "the placement may be too far off for the after-ICP numbers to mean much", err=True)
    click.echo(f"wrote {out / 'geometry-score.json'}: GT->pred median {before['median']:.3f} mm before ICP, "
               f"{after['median']:.3f} mm after")


# --- texture ----------------------------------------------------------------------------------

@score.command("texture")
@click.argument("pred", type=click.Path(path_type=Path))
@click.option("--truth", "truth_dir", type=click.Path(path_type=Path),
              help="Truth folder of a simulated capture: its truth.json names the GT albedo (EXR, linear).")
@click.option("--gt", type=click.Path(path_type=Path), help="Generic form: GT albedo map (EXR linear, or PNG sRGB).")
@click.option("--mask", type=click.Path(path_type=Path),
              help="UV mask (PNG/EXR; in where > 0.5, or its alpha): the face region visible in the capture. "
                   "Default: truth.json's albedo_mask if any, else where both maps have content.")
@click.option("--normalise", type=click.Choice(["gain", "none"]), default="gain", show_default=True,
              help="gain: per-channel least-squares scale of the prediction to the GT inside the mask.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Folder to write (replaced if present).")
def texture(pred: Path, truth_dir: Path | None, gt: Path | None, mask: Path | None, normalise: str, out: Path) -> None:
    """Score the predicted UV albedo map PRED (EXR linear, or PNG/JPEG sRGB) against the GT albedo.

    PSNR and SSIM (sRGB-encoded, inside the mask) and CIEDE2000 colour difference, after
    per-channel gain matching (albedo scale is ambiguous with lighting); the raw numbers too.
    A prediction of another resolution is resized to the GT's.

    OUT gets texture-score.json (schema data_schema/texture-score.v1.schema.json) and
    delta_e.png (per-texel CIEDE2000 on turbo 0-10, black outside the mask).
    """
    from ..score import render
    from ..score import texture as tex

    if (truth_dir is None) == (gt is None):
        raise click.UsageError("give either --truth or --gt")
    source: dict = {"prediction": str(pred)}
    mask_path = mask
    if truth_dir is not None:
        truth, truth_path = read_truth(truth_dir)
        if not truth.get("albedo"):
            raise InputError(truth_path, "the ground truth has no albedo map (albedo is null)")
        gt = truth_path.parent / truth["albedo"]
        if mask_path is None and truth.get("albedo_mask"):
            mask_path = truth_path.parent / truth["albedo_mask"]
        source["truth"] = str(truth_path)
    gt_rgb, gt_alpha = tex.load_map(gt)
    p_rgb, p_alpha = tex.load_map(pred)
    shape = gt_rgb.shape[:2]
    resized = p_rgb.shape[:2] != shape
    p_rgb = tex.fit_to(p_rgb, shape)
    p_alpha = None if p_alpha is None else tex.fit_to(p_alpha, shape)
    if mask_path is not None:
        m = tex.load_mask(mask_path)
        m = tex.fit_to(m.astype(np.float32), shape) > 0.5
        m &= np.isfinite(p_rgb).all(axis=2) & np.isfinite(gt_rgb).all(axis=2)
    else:
        m = tex.default_mask(p_rgb, p_alpha, gt_rgb, gt_alpha)
    if not m.any():
        raise InputError(mask_path or pred, "the mask selects no texel where both maps are defined")
    report, de_map = tex.score(np.nan_to_num(p_rgb), np.nan_to_num(gt_rgb), m, normalise=normalise)
    source.update(gt=str(gt), mask=None if mask_path is None else str(mask_path),
                  mask_source="file" if mask_path is not None else "both maps have content")
    report = {"inputs": source, "resolution": list(shape), "prediction_resized": resized, **report,
              "delta_e_map": {"png": "delta_e.png", "colour_map": render.CMAP, "min": 0.0, "max": 10.0}}
    img = render.colours(de_map.ravel(), 0.0, 10.0).reshape(*shape, 3)
    img[~m] = 0
    with artefacts.atomic_dir(out) as tmp:
        artefacts.write_image(tmp / "delta_e.png", img)
        artefacts.write_json(tmp / "texture-score.json", report, TEXTURE_FORMAT)
    n = report["normalised"]
    psnr = "inf" if n["psnr_db"] is None else f"{n['psnr_db']:.2f}"
    click.echo(f"wrote {out / 'texture-score.json'}: PSNR {psnr} dB, SSIM {n['ssim']:.4f}, "
               f"CIEDE2000 mean {n['ciede2000']['mean']:.2f}")
