#!/usr/bin/env python
"""Regenerate tools/hifihead/frames/data/mediapipe_to_ict.json: MediaPipe FaceMesh's 478
points as surface points of the ICT model, plus the 478 -> Multi-PIE 68 index map.

Method: render face-like heads of the model's topology (the mean and random identities) with
the capture simulator at a grid of head poses, detect MediaPipe landmarks on each rendering,
cast a ray through every landmark pixel back onto the (known) mesh and record the triangle
and barycentric coordinates it hits. A surface point given as (triangle, barycentrics) is the
same anatomical point on every identity of the model, so the hits of all renderings are
mapped onto the mean shape and averaged; the average is snapped to the nearest point of the
mean surface. Per point the table stores that triangle + barycentrics, the nearest vertex,
the spread of the hits (RMS distance in mm on the mean shape: how consistently the detector
lands on the same skin point across poses and identities), the share of renderings in
which it hit the head at all, and flags:

- ``rigid``: moves less than 1.5 mm under a moderate jaw opening, a full blink, a smile and
  brow raises (ICT expression shapes), is not an iris point nor part of the face outline
  (which slides with the silhouette);
- ``pose``: used for the rough PnP pose: every point but the irises and lips (the outline
  and the sliding cheek points included: on simulated captures this halves the yaw bias
  and spread against using the rigid points alone).

The 68-point map takes, for every ICT ``landmarks68`` vertex, the MediaPipe point nearest on
the mean shape among the points of the same facial feature (brows, nose, upper / lower lid,
outer / inner and upper / lower lip; the eye and mouth corners are fixed to MediaPipe's
corner points); the jaw outline 0-16 is matched in the frontal projection, without repeats,
since both detectors place it on the frontal silhouette rather than on fixed skin points.

Usage: python scripts/derive_mediapipe_to_ict.py --model models/ict [--heads 4] [--out PATH]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import open3d as o3d

from hifihead.frames import landmarks as L
from hifihead.frames.simulated import face_like_head, sim_head
from hifihead.model import package
from hifihead.synth import simulator, trajectory
from hifihead.synth.sensor import ColorSensor

OUT = Path(__file__).resolve().parents[1] / "tools/hifihead/frames/data/mediapipe_to_ict.json"
YAWS = (-35, -22, -10, 0, 10, 22, 35)
PITCHES = (-10, 0, 12, 24)
SURFACE_PARTS = ("face", "head_neck", "eyeball_left", "eyeball_right", "mouth_socket", "teeth",
                 "gums_tongue", "eye_socket_left", "eye_socket_right")
EXPRESSION_PROBES = {"jawOpen": 0.3, "eyeBlink_L": 1.0, "eyeBlink_R": 1.0, "mouthSmile_L": 0.5,
                     "mouthSmile_R": 0.5, "browInnerUp_L": 0.5, "browInnerUp_R": 0.5,
                     "browOuterUp_L": 0.5, "browOuterUp_R": 0.5}

# Multi-PIE points -> the MediaPipe points allowed for them (same feature, same lid / lip side:
# with the neutral mouth closed, upper and lower inner-lip points nearly coincide in 3D).
_UPPER_LID = {"right": [246, 161, 160, 159, 158, 157, 173], "left": [466, 388, 387, 386, 385, 384, 398]}
_LOWER_LID = {"right": [7, 163, 144, 145, 153, 154, 155], "left": [249, 390, 373, 374, 380, 381, 382]}
_INNER_UPPER_LIP = [191, 80, 81, 82, 13, 312, 311, 310, 415]
_INNER_LOWER_LIP = [95, 88, 178, 87, 14, 317, 402, 318, 324]
_OUTER_UPPER_LIP = [185, 40, 39, 37, 0, 267, 269, 270, 409]
_OUTER_LOWER_LIP = [146, 91, 181, 84, 17, 314, 405, 321, 375]
_NOSE = [168, 6, 197, 195, 5, 4, 1, 19, 94, 2, 164, 98, 97, 326, 327, 75, 305, 60, 290, 99, 328, 240, 460, 64, 294, 48, 278]
ALLOWED_68 = (
    [L.MP_FACE_OVAL] * 17 + [L.MP_BROW["right"]] * 5 + [L.MP_BROW["left"]] * 5 + [_NOSE] * 9
    + [[33]] + [_UPPER_LID["right"]] * 2 + [[133]] + [_LOWER_LID["right"]] * 2
    + [[362]] + [_UPPER_LID["left"]] * 2 + [[263]] + [_LOWER_LID["left"]] * 2
    + [[61]] + [_OUTER_UPPER_LIP] * 5 + [[291]] + [_OUTER_LOWER_LIP] * 5
    + [[78]] + [_INNER_UPPER_LIP] * 3 + [[308]] + [_INNER_LOWER_LIP] * 3
)
assert len(ALLOWED_68) == 68


def cast(scene, K, pts):
    d = np.stack([(pts[:, 0] - K.cx) / K.fx, (pts[:, 1] - K.cy) / K.fy, np.ones(len(pts))], axis=1)
    rays = np.concatenate([np.zeros_like(d), d], axis=1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy()
    ok = np.isfinite(t)
    uv = hit["primitive_uvs"].numpy().astype(np.float64)
    bary = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
    return ok, hit["primitive_ids"].numpy().astype(np.int64), bary


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="models/ict")
    ap.add_argument("--heads", type=int, default=4, help="the mean plus HEADS-1 random identities")
    ap.add_argument("--kind", choices=["face-like", "population"], default="face-like",
                    help="face-like: painted ICT identities (frames.simulated); population: "
                         "'hifihead synth heads' subjects (generated at 256 px in a temporary folder)")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--dump", type=Path, help="also save the raw hits (npz) for analysis")
    args = ap.parse_args(argv)
    t0 = time.time()
    model = package.load(args.model)
    parts = np.array(model.part_names)[model.triangle_part]
    surf = np.flatnonzero(np.isin(parts, SURFACE_PARTS))
    mean = model.mean.astype(np.float64)
    det = L.MediaPipeFaceMesh(tracking=False)
    n = 478
    renders = []                             # (yaw, pitch, camera-space vertices, detected points)
    rng = np.random.default_rng(11)
    poses = [(y, p) for y in YAWS for p in PITCHES]
    import tempfile
    tmpdir = tempfile.TemporaryDirectory(prefix="derive-mp-ict-")
    for h in range(args.heads):
        if args.kind == "population":
            head = sim_head(model, Path(args.model), 100 + h, Path(tmpdir.name))
            verts = head.vertices
        else:
            verts = mean if h == 0 else model.shape(0.8 * rng.standard_normal(model.identity.shape[0]))
            head = face_like_head(model, seed=100 + h, vertices=verts)
        cfg = simulator.SimConfig(protocol=trajectory.Protocol(n_frames=len(poses), blinks=0, mouth_openings=0,
                                                               roll_jitter_deg=0.0, distance_sway_m=0.0),
                                  color=replace(ColorSensor(), blur_fraction=0.0), seed=200 + h)
        plan = simulator.plan_capture(head, cfg)
        plan.angles["yaw"] = np.array([p[0] for p in poses], float)
        plan.angles["pitch"] = np.array([p[1] for p in poses], float)
        plan.angles["roll"] = np.zeros(len(poses))
        plan.angles["distance"] = np.full(len(poses), 0.42)
        for i, (yaw, pitch) in enumerate(poses):
            f = simulator.render_frame(head, cfg, plan, i)
            lm = det.detect(f["color"], i)
            if lm is None:
                continue
            T = f["model_to_camera"]
            renders.append((h, yaw, pitch, np.asarray(verts) @ T[:3, :3].T + T[:3, 3], lm.points))
        print(f"head {h}: rendered ({time.time() - t0:.0f} s)", file=sys.stderr)
    det.close()
    K = simulator.TRUEDEPTH_PORTRAIT
    tris_surf = model.triangles[surf]

    def observe(reference):
        """Per landmark the mean-shape points of its hits, keeping only renderings in which
        the reference surface point is visible (not hidden behind the nose or cheek)."""
        out = [[] for _ in range(n)]
        heads_of.clear()
        heads_of.extend([] for _ in range(n))
        tried = np.zeros(n, int)
        for h, yaw, pitch, v_cam, pts in renders:
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(v_cam.astype(np.float32)), o3d.core.Tensor(tris_surf.astype(np.uint32)))
            ok, prim, bary = cast(scene, K, pts)
            tri = surf[np.where(ok, prim, 0)]
            p_mean = np.einsum("nk,nkd->nd", bary, mean[model.triangles[tri]])
            if reference is None:
                use = ok & (abs(yaw) <= 10) & (0 <= pitch <= 12)
            else:
                rt, rb = reference
                ref_cam = np.einsum("nk,nkd->nd", rb, v_cam[model.triangles[rt]])
                d = ref_cam / np.linalg.norm(ref_cam, axis=1, keepdims=True)
                hit = scene.cast_rays(o3d.core.Tensor(np.concatenate([np.zeros_like(d), d], 1).astype(np.float32)))
                visible = hit["t_hit"].numpy() > np.linalg.norm(ref_cam, axis=1) - 0.004
                use = ok & visible
                tried += visible
            for j in np.flatnonzero(use):
                out[j].append(p_mean[j])
                heads_of[j].append((h, yaw, pitch))
        return out, tried

    def snap(points):
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(mean.astype(np.float32)), o3d.core.Tensor(tris_surf.astype(np.uint32)))
        cp = scene.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))
        tri = surf[cp["primitive_ids"].numpy().astype(np.int64)]
        uv = cp["primitive_uvs"].numpy().astype(np.float64)
        return tri, np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)

    heads_of: list[list[int]] = []
    hits, _ = observe(None)
    missing = [j for j in range(n) if not hits[j]]
    if missing:
        raise SystemExit(f"points never hit the head in a frontal view: {missing}")
    for _round in range(2):
        avg = np.array([np.mean(hs, axis=0) for hs in hits])
        prev_hits, prev_heads = hits, [list(h) for h in heads_of]
        hits, tried = observe(snap(avg))
        for j in range(n):
            if not hits[j]:   # its snapped point is hidden in every rendering: keep the last estimate
                print(f"point {j}: never visible at its snapped position; keeping the previous estimate",
                      file=sys.stderr)
                hits[j], heads_of[j] = prev_hits[j], prev_heads[j]
                tried[j] = max(tried[j], len(hits[j]))
    detected = len(renders)
    # snap averages onto the mean surface
    avg = np.array([np.mean(hs, axis=0) for hs in hits])
    tri, bary = snap(avg)
    snapped = np.einsum("nk,nkd->nd", bary, mean[model.triangles[tri]])
    corner = model.triangles[tri][np.arange(n), np.argmax(bary, axis=1)]
    spread = np.array([np.sqrt(np.mean(np.sum((np.asarray(hs) - a) ** 2, axis=1))) * 1e3 for hs, a in zip(hits, avg)])
    # spread within one head (across poses only): what rigidity checks between views see
    within = np.zeros(n)
    for j in range(n):
        hs, hh = np.asarray(hits[j]), np.asarray(heads_of[j])[:, 0]
        sq = [np.sum((hs[hh == k] - hs[hh == k].mean(axis=0)) ** 2, axis=1) for k in np.unique(hh)]
        within[j] = np.sqrt(np.mean(np.concatenate(sq))) * 1e3
    # worst single hit: how far the detector strays at the least favourable pose and identity
    drift = np.array([np.max(np.linalg.norm(np.asarray(hs) - a, axis=1)) * 1e3 for hs, a in zip(hits, avg)])

    # rigidity from the model's expression shapes
    names = model.expression_names
    motion = np.zeros(model.n_vertices)
    for name, w in EXPRESSION_PROBES.items():
        if name in names:
            motion = np.maximum(motion, w * np.linalg.norm(model.expressions[names.index(name)], axis=1))
    point_motion = np.einsum("nk,nk->n", bary, motion[model.triangles[tri]]) * 1e3
    iris = np.isin(np.arange(n), L.MP_IRIS["left"] + L.MP_IRIS["right"])
    outline = np.isin(np.arange(n), L.MP_FACE_OVAL)
    rigid = (point_motion < 1.5) & ~iris & ~outline
    lips = np.isin(np.arange(n), L.MP_LIPS)
    pose = ~iris & ~lips

    # 478 -> 68: nearest allowed point on the mean shape; the jaw outline (0-16) is a
    # silhouette contour, so it is matched in the frontal projection (x, y) instead
    lm68 = np.asarray(model.vertex_sets["landmarks68"])
    to68, err68 = [], []
    for k, allowed in enumerate(ALLOWED_68):
        cand = np.array(allowed)
        dims = slice(0, 2) if k < 17 else slice(0, 3)
        d = np.linalg.norm(snapped[cand][:, dims] - mean[lm68[k]][dims], axis=1)
        if k < 17 and k > 0:   # keep the outline in order and without repeats
            d = d + 1e3 * np.isin(cand, to68)
        to68.append(int(cand[np.argmin(d)]))
        err68.append(float(np.linalg.norm(snapped[to68[-1]] - mean[lm68[k]]) * 1e3))
    table = {
        "description": "MediaPipe FaceMesh (478, refined irises) -> ICT-FaceKit surface points; "
                       "regenerate with scripts/derive_mediapipe_to_ict.py",
        "model": model.manifest.get("name", "ict"), "model_vertices": model.n_vertices,
        "method": {"heads": args.heads, "kind": args.kind, "yaw_deg": list(YAWS), "pitch_deg": list(PITCHES),
                   "renderings": len(renders), "detected": detected, "detector": f"mediapipe {det.version}"},
        "accuracy_mm": {
            "spread_median": round(float(np.median(spread)), 3), "spread_p90": round(float(np.percentile(spread, 90)), 3),
            "spread_rigid_median": round(float(np.median(spread[rigid])), 3),
            "spread_rigid_p90": round(float(np.percentile(spread[rigid], 90)), 3),
            "within_head_median": round(float(np.median(within)), 3),
            "within_head_p90": round(float(np.percentile(within, 90)), 3),
            "within_head_rigid_median": round(float(np.median(within[rigid])), 3),
            "spread_outline_median": round(float(np.median(spread[outline])), 3),
            "snap_distance_median": round(float(np.median(np.linalg.norm(avg - snapped, axis=1)) * 1e3), 3),
            "to68_distance_median": round(float(np.median(err68)), 3),
            "to68_distance_max": round(float(np.max(err68)), 3),
        },
        "n_rigid": int(rigid.sum()), "n_pose": int(pose.sum()),
        "to_multipie68": to68,
        "to_multipie68_distance_mm": [round(e, 2) for e in err68],
        "points": [{"index": j, "triangle": int(tri[j]), "bary": [round(float(b), 5) for b in bary[j]],
                    "vertex": int(corner[j]), "spread_mm": round(float(spread[j]), 3),
                    "within_head_mm": round(float(within[j]), 3),
                    "drift_mm": round(float(drift[j]), 3), "hit_rate": round(len(hits[j]) / max(tried[j], 1), 3),
                    "expression_motion_mm": round(float(point_motion[j]), 3),
                    "rigid": bool(rigid[j]), "pose": bool(pose[j])} for j in range(n)],
    }
    if args.dump:
        np.savez(args.dump, avg=avg, snapped=snapped, spread=spread, within=within, rigid=rigid,
                 hits=np.array([np.asarray(x) for x in hits], dtype=object),
                 heads=np.array([np.asarray(x) for x in heads_of], dtype=object), allow_pickle=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(table, indent=None, separators=(",", ":")) + "\n")
    print(json.dumps({k: table[k] for k in ("method", "accuracy_mm", "n_rigid", "n_pose")}, indent=1))
    print(f"wrote {args.out} ({time.time() - t0:.0f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
