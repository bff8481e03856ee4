"""What the optimize stage writes: meshes, albedo, renders, overlays, loss curves, optimize.json."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from .. import artefacts
from ..arrays import float32
from ..color import srgb_encode_8bit

FORMAT = "hifihead.optimize/1"


def resample_albedo(alb, n: int, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """An AlbedoModel's mean (3, r, r) and first n modes (n, 3, r, r) at ``resolution``
    (area-averaged; the optimisation samples the map bilinearly at about a texel per pixel)."""
    def rs(m):
        m = float32(m)
        if m.shape[0] != resolution:
            m = cv2.resize(m, (resolution, resolution), interpolation=cv2.INTER_AREA)
        return m.transpose(2, 0, 1)

    mean = rs(alb.mean)
    basis = np.stack([rs(alb.basis[k]) for k in range(n)]) if n else np.zeros((0, 3, resolution, resolution), np.float32)
    return mean, basis


def init_texture(init_dir: Path, idoc: dict, resolution: int) -> np.ndarray | None:
    """fit-init's blended texture (3, r, r) (linear RGB), used as a fixed albedo when there is
    no albedo model (it carries fit-init's lighting; the per-view SH absorbs the difference)."""
    name = (idoc.get("files") or {}).get("texture", "texture.exr")
    path = init_dir / name
    if not path.is_file():
        return None
    tex = np.asarray(artefacts.read_exr(path), np.float32)
    if tex.ndim != 3 or tex.shape[2] < 3:
        return None
    tex = tex[..., :3]
    if tex.shape[0] != resolution:
        tex = cv2.resize(tex, (resolution, resolution), interpolation=cv2.INTER_AREA)
    return tex.transpose(2, 0, 1)


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _dots(img: np.ndarray, pts: np.ndarray, colour: tuple[int, int, int], r: int = 1) -> None:
    for x, y in pts[np.isfinite(pts).all(1)]:
        cv2.circle(img, (int(round(x)), int(round(y))), r, colour, -1, lineType=cv2.LINE_AA)


def plot_losses(history: dict[str, list[float]], path: Path, panel: tuple[int, int] = (256, 192)) -> None:
    """Small multiples of the loss curves (one panel per term that is ever non-zero), drawn
    with OpenCV: matplotlib's import and savefig cost ~1.7 s, most of the stage's output time.
    Each panel: the curve over the iterations, its first / min / last values, the y range."""
    keys = [k for k, v in history.items() if np.isfinite(v).any() and np.nanmax(np.abs(v)) > 0]
    n = max(1, len(keys))
    cols = min(4, n)
    rows = (n + cols - 1) // cols
    W, H = panel
    img = np.full((rows * H, cols * W, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for i, k in enumerate(keys):
        x0, y0 = (i % cols) * W, (i // cols) * H
        y = np.asarray(history[k], np.float64)
        ok = np.isfinite(y)
        lo, hi = float(np.min(y[ok])), float(np.max(y[ok]))
        span = hi - lo if hi > lo else max(abs(hi), 1e-12)
        left, right, top, bottom = x0 + 46, x0 + W - 8, y0 + 22, y0 + H - 26
        cv2.rectangle(img, (left, top), (right, bottom), (160, 160, 160), 1)
        xs = left + (right - left) * np.arange(len(y)) / max(len(y) - 1, 1)
        ys = bottom - (bottom - top) * (y - lo) / span
        pts = np.stack([xs, ys], 1)[ok]
        if len(pts) > 1:
            cv2.polylines(img, [np.round(pts * 16).astype(np.int32)], False, (180, 100, 30), 1, cv2.LINE_AA, shift=4)
        elif len(pts) == 1:
            cv2.circle(img, tuple(int(v) for v in np.round(pts[0])), 2, (180, 100, 30), -1)
        cv2.putText(img, k, (x0 + 8, y0 + 15), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, f"{hi:.3g}", (x0 + 2, top + 8), font, 0.32, (90, 90, 90), 1, cv2.LINE_AA)
        cv2.putText(img, f"{lo:.3g}", (x0 + 2, bottom), font, 0.32, (90, 90, 90), 1, cv2.LINE_AA)
        first, last = y[ok][0], y[ok][-1]
        cv2.putText(img, f"iteration 0-{len(y) - 1}: {first:.3g} -> {last:.3g}", (left, y0 + H - 8), font, 0.32,
                    (60, 60, 60), 1, cv2.LINE_AA)
    artefacts.write_image(path, img)


def _as68(projected: np.ndarray | None, n_views: int) -> np.ndarray:
    """(B, 68, 2) crop px of the Multi-PIE points from the landmark rows of ``optimize.setup``
    (rows 0-50 are points 17-67; the jaw 0-16 is matched dynamically and left NaN)."""
    out = np.full((n_views, 68, 2), np.nan)
    if projected is not None:
        out[:, 17:68] = projected[:, :51]
    return out


def quality(pb, res, ident: np.ndarray, init_ident, s) -> dict:
    """The ground-truth-free measures of ``fitting.quality`` for optimize.json: inner-landmark
    reprojection error of the final fit and of fit-init's parameters, the identity coefficients'
    size in sd, each view's depth quality and the MAP depth weight it got."""
    from . import quality as Q
    from .optimize_inputs import _fit_vector

    B = len(pb.views)
    det = np.stack([v.p68 for v in pb.views])
    px = np.array([v.box[2] / v.size for v in pb.views])
    use = np.zeros((B, 68), bool)
    use[:, 17:68] = res.lm_weight[:, :51] > 0
    use0 = use.copy()
    if res.lm_weight_init is not None:
        use0[:, 17:68] = res.lm_weight_init[:, :51] > 0
    both = use & use0
    depth = []
    for v, q in zip(pb.views, pb.depth_quality or []):
        depth.append({"group": v.group, **q.to_dict(),
                      "depth_weight": Q.depth_weight(q, s.depth_noise_reference_mm),
                      "facial_hair_pixels": 0 if v.hair_mask is None else int(v.hair_mask.sum())})
    return {
        "landmarks_inner": {"final": Q.landmark_error(_as68(res.projected, B), det, both, px),
                            "fit_init": Q.landmark_error(_as68(res.projected_init, B), det, both, px)},
        "identity_cosine": res.identity_cosine,
        "identity": Q.coefficient_stats(ident),
        "identity_fit_init": Q.coefficient_stats(_fit_vector(init_ident, len(ident))),
        "depth": depth,
    }


def write(out: Path, views_dir: Path, init_dir: Path, model_dir: Path, albedo_dir, vdoc, idoc, model, alb, pb, res,
          s, t0: float) -> dict:
    p = res.params
    ident = p.identity.detach().cpu().numpy().astype(np.float64)
    V = model.shape(ident)                                           # neutral face, model coordinates
    if res.identity_offset is not None:                              # + the detail beyond the basis
        V = V + res.identity_offset
    names = [v.group for v in pb.views]
    front = names.index("front") if "front" in names else 0
    Tf = res.poses[front]
    if alb is not None:
        coeffs = p.albedo.detach().cpu().numpy()
        albedo_map = alb.albedo(coeffs)
    else:
        coeffs = None
        albedo_map = None
        tex = init_texture(init_dir, idoc, int((idoc.get("texture") or {}).get("resolution", 512)))
        if tex is not None:
            albedo_map = tex.transpose(1, 2, 0)
    with artefacts.atomic_dir(out) as tmp:
        artefacts.write_ply(tmp / "mesh.ply", V, model.triangles)
        if res.identity_offset is not None:
            artefacts.write_npy(tmp / "identity_offset.npy", res.identity_offset.astype(np.float32))
        artefacts.write_ply(tmp / "mesh_front.ply", V @ Tf[:3, :3].T + Tf[:3, 3], model.triangles)
        artefacts.write_json(tmp / "mesh_front.json", {"reference_frame": int(pb.views[front].frame), "camera": "upright"})
        if albedo_map is not None:
            artefacts.write_exr(tmp / "albedo.exr", albedo_map)
            artefacts.write_image(tmp / "albedo.png", srgb_encode_8bit(albedo_map))
        (tmp / "renders").mkdir()
        (tmp / "overlays").mkdir()
        rgb = res.renders.rgb.detach().cpu().numpy()
        mask = res.renders.mask.cpu().numpy()
        for b, v in enumerate(pb.views):
            r8 = srgb_encode_8bit(rgb[b])
            artefacts.write_image(tmp / "renders" / f"{v.group}.png", r8)
            inp = np.round(v.srgb * 255).astype(np.uint8)
            ov = np.where(mask[b][..., None], (0.5 * inp + 0.5 * r8).astype(np.uint8), inp)
            ov = np.ascontiguousarray(ov)
            used = res.lm_weight[b] > 0
            det = pb.lm_obs[b].cpu().numpy() * (pb.size / 300.0)
            _dots(ov, det[used], (0, 255, 0))
            _dots(ov, res.projected[b][used], (255, 0, 0))
            artefacts.write_image(tmp / "overlays" / f"{v.group}.png", ov)
        history = {k: [_finite(x) for x in v] for k, v in res.history.items()}
        artefacts.write_json(tmp / "losses.json", {"iterations": len(res.history["total"]) - 1,
                                                   "schedule": res.schedule, "weights": s.to_dict()["weights"],
                                                   "history": history})
        plot_losses(res.history, tmp / "losses.png")
        res.timings["total_s"] = time.perf_counter() - t0
        sh = p.sh.detach().cpu().numpy()
        expr = p.expression.detach().cpu().numpy()
        doc = {
            "views": str(views_dir), "fit_init": str(init_dir), "model": str(model_dir),
            "albedo_model": None if albedo_dir is None else str(albedo_dir),
            "settings": s.to_dict(),
            "reference": {"group": names[front], "frame": int(pb.views[front].frame), "camera": "upright"},
            "shape": {"n_components": int(len(ident)), "identity": ident},
            "albedo": None if coeffs is None else {"n_components": int(len(coeffs)), "coefficients": coeffs},
            "views_used": [
                {"group": v.group, "frame": int(v.frame), "model_to_camera": res.poses[b].reshape(-1),
                 "fit_init_model_to_camera": v.pose.reshape(-1),
                 "sh": sh[b].T.reshape(-1), "expressions": dict(zip(s.expressions, expr[b].tolist())),
                 "crop": {"size": v.size, "box": list(v.box), "intrinsics": v.intrinsics.tolist()},
                 "pixels": {"rendered": int(mask[b].sum()), "photo": int(v.photo_mask.sum()),
                            "depth": int(((v.depth > 0) & v.face_mask).sum())}}
                for b, v in enumerate(pb.views)],
            "sh_layout": "per view 27 values: 9 irradiance-basis coefficients (H_0 = 1 is unit ambient) for R, then G, then B",
            "final_losses": {k: _finite(v) for k, v in res.final.items()},
            "identity_cosine": res.identity_cosine,
            "quality": quality(pb, res, ident, idoc["shape"]["identity"], s),
            "refine": res.refine,
            "vertex_refine": res.vertex_refine,
            "timings": res.timings,
            "notes": res.notes,
            "files": {"mesh": "mesh.ply", "mesh_front": "mesh_front.ply",
                      "identity_offset": None if res.identity_offset is None else "identity_offset.npy",
                      "albedo": None if albedo_map is None else "albedo.exr",
                      "renders": {n: f"renders/{n}.png" for n in names},
                      "overlays": {n: f"overlays/{n}.png" for n in names},
                      "losses": "losses.json", "losses_plot": "losses.png"},
        }
        artefacts.write_json(tmp / "optimize.json", doc, FORMAT)
    return artefacts.read_json(out / "optimize.json")

