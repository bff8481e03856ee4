"""Writing the views folder: views.json, per-view images, report.json and the contact sheet."""

from __future__ import annotations

import os
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .. import artefacts
from ..capture.camera import rotate_image
from ..capture.folder import Capture
from . import depth as D
from . import landmarks as L
from .screening import DEFECTS, FrameInfo
from .selection import View
from .settings import Settings

VIEWS_FORMAT = "hifihead.views/1"
REPORT_FORMAT = "hifihead.select-frames-report/1"
CONVENTION = ("Images, depth maps, intrinsics, landmarks and poses refer to the UPRIGHT image (the stored "
              "frame turned rotation_to_upright degrees clockwise). Camera frames follow OpenCV (x right, "
              "y down, z forward), metres. Depth is registered to the colour camera: depth pixel (u, v) with "
              "value z back-projects with depth_intrinsics to a point of the colour camera frame. "
              "Matrices are 4x4 row-major. rough_pose.model_to_camera maps model coordinates (mean face of "
              "the model package) to this view's camera; front_to_view maps points in the front view's "
              "camera frame to this view's camera frame (the head's motion; identity for the front view).")


def reason_counts(frames: list[FrameInfo]) -> dict[str, int]:
    out: dict[str, int] = {}
    for f in frames:
        for r in f.reasons:
            out[r] = out.get(r, 0) + 1
    return out


def failure_summary(frames: list[FrameInfo], n_faces: int, front_in_window: int) -> str:
    counts = reason_counts(frames)
    parts = ", ".join(f"{k} {v}" for k, v in sorted(counts.items()) if k != "not_kept") or "none"
    msg = (f"{len(frames)} frames, {n_faces} with a face, {front_in_window} in the front pose window "
           f"after screening; frames dropped by reason: {parts}")
    if len(frames) <= 8:   # stills: say what each one was
        each = []
        for f in frames:
            pose = f" yaw {f.pose.yaw:+.0f} pitch {f.pose.pitch:+.0f}" if f.pose.ok else ""
            each.append(f"#{f.index}{pose} ({', '.join(f.reasons) or f.group})")
        msg += " [" + "; ".join(each) + "]"
    return msg


def _r(x: float, nd: int = 4) -> float | None:
    return None if x is None or not np.isfinite(x) else round(float(x), nd)


def _frame_entry(f: FrameInfo, cap: Capture) -> dict[str, Any]:
    status = ("selected" if f.extra.get("selected") else "skipped" if not f.detected
              else "rejected" if any(r != "not_kept" for r in f.reasons) else "not_kept" if f.reasons else "candidate")
    e: dict[str, Any] = {"index": f.index, "timestamp": cap.frames[f.index].timestamp, "face": f.landmarks is not None,
                         "status": status, "reasons": list(f.reasons), "group": f.group}
    if f.landmarks is not None:
        e.update({"yaw_deg": _r(f.pose.yaw, 2), "pitch_deg": _r(f.pose.pitch, 2), "roll_deg": _r(f.pose.roll, 2),
                  "pnp_residual_px": _r(f.pose.residual_px, 3), "eye_openness": _r(f.eye), "mouth_openness": _r(f.mouth),
                  "face_size": _r(f.face_size), "blur_score": _r(f.sharpness, 3)})
    if "rigidity" in f.extra:
        e["rigidity"] = f.extra["rigidity"]
    for key in ("rigid_landmarks_3d", "chin_to_bridge_mm"):
        if key in f.extra:
            e[key] = f.extra[key]
    return e


def _pts(a: np.ndarray, nd: int) -> list:
    return [None if not np.isfinite(p).all() else [round(float(x), nd) for x in p] for p in a]


def write(out: Path, cap: Capture, model_dir: Path, model, scheme: L.Scheme, settings: Settings,
          frames: list[FrameInfo], chosen: dict[str, View], groups: dict[str, dict], det_info: dict,
          timings: dict[str, float], t_start: float) -> tuple[dict, dict]:
    t = time.perf_counter()
    rot = cap.rotation_to_upright
    out = Path(out)
    found = [g.name for g in settings.groups if g.name in chosen]
    missing = [g.name for g in settings.groups if g.name not in chosen]
    with artefacts.atomic_dir(out) as tmp, ThreadPoolExecutor(1) as pool:
        # the contact sheet (four decodes, a resize, a PNG encode: OpenCV, outside the GIL)
        # beside the views' files
        sheet = pool.submit(_contact_sheet, tmp / "contact_sheet.png", cap, chosen, settings, scheme)
        entries = []
        for g in found:
            v = chosen[g]
            f = v.frame
            (tmp / g).mkdir()
            src = cap.root / cap.frames[f.index].color
            if rot == 0:
                color_rel = f"{g}/color{src.suffix.lower()}"
                shutil.copyfile(src, tmp / color_rel)
            else:
                color_rel = f"{g}/color.png"
                artefacts.write_image(tmp / color_rel, rotate_image(cap.color(f.index), rot))
            artefacts.write_exr(tmp / g / "depth.exr", v.depth)
            if g == "front":
                rel, method, rig = np.eye(4), "identity", None
            else:
                accepted = "matrix" in v.icp
                rel = v.icp["matrix"] if accepted else v.fit.matrix
                method = "ransac+icp" if accepted else "ransac"
                rig = {"landmarks_used": int(v.used.sum()), "inliers": v.fit.n_inliers,
                       "inlier_fraction": round(v.fit.inlier_fraction, 4), "rms_mm": round(v.fit.rms_m * 1e3, 3),
                       "ransac_front_to_view": np.round(v.fit.matrix, 7).reshape(-1).tolist(),
                       "icp": v.icp.get("report")}
            p2 = f.landmarks.points
            p3 = v.points3d
            # fused from unfiltered frames: no filter blur (the temporal mean stands in for it);
            # a view no neighbour joined keeps its filtered depth
            unfiltered = bool(v.fusion) and not v.fusion.get("bilateral", True) and v.fusion["frames_used"] > 1
            depth_blur = 0.0 if unfiltered else D.filter_blur_px(settings.depth)
            entries.append({
                "group": g, "frame": f.index, "timestamp": cap.frames[f.index].timestamp,
                "source": cap.frames[f.index].source, "color": color_rel, "depth": f"{g}/depth.exr",
                "color_intrinsics": v.color_K.to_json(), "depth_intrinsics": v.depth_K.to_json(),
                "landmarks": {"scheme": scheme.name, "points2d": _pts(p2, 3), "points3d": _pts(p3, 6)},
                "multipie68": {"points2d": _pts(L.to_multipie68(scheme, p2), 3),
                               "points3d": _pts(L.to_multipie68(scheme, p3), 6)},
                "rough_pose": f.pose.to_json(),
                "front_to_view": np.round(rel, 7).reshape(-1).tolist(), "relative_pose_method": method,
                "blur_score": round(f.sharpness, 3), "rigidity": rig, "depth_fusion": v.fusion,
                "depth_blur_px": round(depth_blur, 4),
            })
        views_json = {
            "capture": os.path.relpath(cap.root.resolve(), out.resolve().parent),
            "capture_abs": str(cap.root.resolve()), "model": str(model_dir),
            "mode": cap.manifest["mode"], "rotation_to_upright_applied": rot, "convention": CONVENTION,
            "groups_found": found, "groups_missing": missing,
            "missing_reasons": {g: groups[g].get("missing", "") for g in missing},
            "landmark_scheme": scheme.name, "views": entries,
        }
        artefacts.write_json(tmp / "views.json", views_json, VIEWS_FORMAT)
        sheet.result()
        timings["output"] = time.perf_counter() - t
        timings["total"] = time.perf_counter() - t_start
        counts = reason_counts(frames)
        report_json = {
            "capture": str(cap.root), "mode": cap.manifest["mode"], "n_frames": len(frames),
            "rotation_to_upright": rot, "detector": det_info, "landmark_scheme": scheme.name,
            "counts": {"faces": sum(f.landmarks is not None for f in frames),
                       "kept": sum(f.kept for f in frames), "selected": len(chosen),
                       "by_reason": counts,
                       "rejected": sum(any(r in DEFECTS for r in f.reasons) for f in frames)},
            "groups": {g.name: {**groups[g.name], "selected": chosen[g.name].frame.index if g.name in chosen else None}
                       for g in settings.groups},
            "groups_found": found, "groups_missing": missing,
            "timings_s": {k: round(v, 4) for k, v in timings.items()},
            "settings": settings.to_json(),
            "frames": [_frame_entry(f, cap) for f in frames],
        }
        artefacts.write_json(tmp / "report.json", report_json, REPORT_FORMAT)
    return views_json, report_json


def _contact_sheet(path: Path, cap: Capture, chosen: dict[str, View], settings: Settings, scheme: L.Scheme,
                   height: int = 400) -> None:
    tiles = []
    for g in settings.groups:
        if g.name not in chosen:
            tile = np.full((height, height * 3 // 4, 3), 60, np.uint8)
            cv2.putText(tile, f"{g.name}: missing", (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (230, 230, 230), 1, cv2.LINE_AA)
            tiles.append(tile)
            continue
        v = chosen[g.name]
        img = rotate_image(cap.color(v.frame.index), cap.rotation_to_upright)
        s = height / img.shape[0]
        tile = cv2.resize(img, (round(img.shape[1] * s), height), interpolation=cv2.INTER_AREA)
        pts = (v.frame.landmarks.points + 0.5) * s - 0.5
        used = v.used if v.used is not None else np.zeros(len(pts), bool)
        inl = np.zeros(len(pts), bool)
        if v.fit is not None and v.used is not None:
            inl[np.flatnonzero(v.used)[v.fit.inliers]] = True
        elif g.name == "front":   # the reference: its rigid landmarks with depth
            inl = scheme.rigid & np.isfinite(v.points3d).all(axis=1)
        for k, (x, y) in enumerate(pts):
            colour = (0, 255, 0) if inl[k] else (255, 60, 60) if used[k] else (255, 255, 0)
            cv2.circle(tile, (int(round(x)), int(round(y))), 1, colour, -1, cv2.LINE_AA)
        f = v.frame
        lines = [f"{g.name}: frame {f.index}", f"yaw {f.pose.yaw:+.1f} pitch {f.pose.pitch:+.1f}",
                 f"blur score {f.sharpness:.0f}"]
        if v.fit is not None:
            lines.append(f"rigid {v.fit.n_inliers}/{len(v.fit.inliers)} ({v.fit.rms_m * 1e3:.1f} mm)")
        for k, line in enumerate(lines):
            cv2.putText(tile, line, (8, 22 + 20 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(tile, line, (8, 22 + 20 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    sheet = np.concatenate([np.pad(t, ((0, 0), (0, 6), (0, 0))) for t in tiles], axis=1)
    artefacts.write_image(path, sheet)
