"""The RGB-D optimisation (paper Sec. "Optimization"): analysis by synthesis over all views.

Parameters P = {identity coefficients, albedo coefficients, per-view SH lighting (9 x 3),
per-view pose (axis-angle + translation, a delta on fit-init's pose, rotating about the
head's centre so that rotation and translation do not trade off), optional per-view
expression weights}. Each Adam step renders every view with the deferred renderer
(``render.deferred``) at the crop resolution and minimises

    w_rgb L_rgb + w_depth L_depth + w_id L_id + w_lan L_lan + w_shp |c|^2 + w_alb |a|^2

(``fitting.losses``). That is the joint schedule (``optimise``); the default is geometry first
(``optimise_geometry_first``, issue 14): the Gauss-Newton depth fit below with every view's pose
free, from fit-init's start, then albedo and light solved on that geometry and polished by a
few Adam steps with every term: the same objective at ~1/10 of the cost, and the depth's
optimum, which 150 joint Adam steps did not reach. Joint schedule: after the last step,
``fitting.depth_refine`` fits the identity and one
rigid correction to the views' fused depth by robust Gauss-Newton (``refine`` settings; Adam
on the joint objective stops well short of the depth's own optimum); the final render, losses
and outputs are of the refined fit. Only the face-part triangles of UV tile 0 are drawn: the albedo map
covers that tile, and the eyeballs need not occlude anything because the photometric mask
excludes the eye openings and the depth/landmark terms never look inside them (the eyeballs
sit behind the lids; without them the eye holes are simply uncovered pixels).

The identity network costs ~0.7 s per forward+backward on this CPU, so its gradient is
recomputed every ``identity_every`` steps on the front view (render composited over the
input, so the network sees a whole face) and the stored gradient is added at every step in
between: a stale but continuous force, instead of a jolt every k-th step.

The jaw contour is dynamic: every ``refresh_every`` steps each detected outline point is
matched to the nearest projected occluding-contour vertex of the current shape (normal
perpendicular to the view ray, below the eyes), and landmarks whose model point faces away
from the camera are switched off for that view.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..devices import torch_device
from ..errors import InputError
from ..model import package
from ..render import deferred as D
from . import appearance as A
from . import crops as C
from . import geometry_worker as GW
from . import landmarks as LM
from . import losses as Lo
from . import quality as Q
from .adam import Adam
from .optimize_inputs import (INIT_FORMAT, VIEWS_FORMAT, _fit_vector, load_inputs,  # noqa: F401 (re-exported)
                              multiview_settings, single_view_settings, smile_score)
from .settings import Settings

FORMAT = "hifihead.optimize/1"
LOSS_NAMES = ("rgb", "depth", "identity", "landmarks", "shape_reg", "albedo_reg", "expression_reg")


class Timers(dict):
    """Wall and CPU seconds per phase: ``t = T.start(); ...; T.add("forward", t)`` adds to
    ``forward_s`` and ``forward_cpu_s`` (CPU of all the process's threads: on a loaded shared
    machine wall time says little, CPU time says what the work costs)."""

    @staticmethod
    def start() -> tuple[float, float]:
        return time.perf_counter(), time.process_time()

    def add(self, key: str, t: tuple[float, float]) -> None:
        self[f"{key}_s"] = self.get(f"{key}_s", 0.0) + time.perf_counter() - t[0]
        self[f"{key}_cpu_s"] = self.get(f"{key}_cpu_s", 0.0) + time.process_time() - t[1]


# --- small torch helpers ---------------------------------------------------------------------

def rodrigues(w: torch.Tensor) -> torch.Tensor:
    """Axis-angle (B, 3) -> rotation matrices (B, 3, 3); smooth at 0."""
    theta2 = (w * w).sum(-1, keepdim=True)
    theta = (theta2 + 1e-24).sqrt()
    k = w / theta
    K = torch.zeros(w.shape[0], 3, 3, dtype=w.dtype, device=w.device)
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K = K - K.transpose(1, 2)
    s, c = torch.sin(theta)[..., None], torch.cos(theta)[..., None]
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(K)
    return eye + s * K + (1 - c) * (K @ K)


def srgb_encode(x: torch.Tensor) -> torch.Tensor:
    """Differentiable sRGB transfer function of linear [0, 1] values (clamped)."""
    x = x.clamp(0.0, 1.0)
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp_min(1e-8).pow(1 / 2.4) - 0.055)


# --- problem set-up --------------------------------------------------------------------------

@dataclass
class Problem:
    """Everything fixed during the optimisation (torch tensors on the device).

    sub: (n,) model vertex ids used; mean (n, 3), basis (K, n, 3), expr (E, n, 3) on them;
    tris (F, 3) long into sub; tri_uv (F, 3, 2); lm_idx (L, 3) into sub, lm_bary (L, 3),
    lm_obs (B, L, 2) crop px, lm_w (B, L); contour_obs (B, 17, 2), contour_cand (Q,) into sub;
    intr (B, 4); obs_rgb (B*S*S, 3); obs_depth (B*S*S,); w_photo, w_depth, clip (B*S*S,).
    """

    views: list[C.ViewCrop]
    size: int
    sub: np.ndarray
    mean: torch.Tensor
    basis: torch.Tensor
    expr: torch.Tensor | None
    tris: torch.Tensor
    tri_uv: torch.Tensor
    lm_idx: torch.Tensor
    lm_bary: torch.Tensor
    lm_obs: torch.Tensor
    lm_w: torch.Tensor
    contour_obs: torch.Tensor
    contour_cand: np.ndarray
    intr: torch.Tensor
    obs_rgb: torch.Tensor
    obs_depth: torch.Tensor
    w_photo: torch.Tensor
    w_depth: torch.Tensor
    clip: torch.Tensor
    centre: torch.Tensor          # (B, 3) head centre in each camera (fit-init pose)
    R0: torch.Tensor              # (B, 3, 3)
    t0: torch.Tensor              # (B, 3)
    rays: torch.Tensor            # (B*S*S, 3) pixel rays of the crops
    depth_scale: torch.Tensor | None = None   # (B*S*S,) MAP factor of each view's depth noise
    depth_quality: list[Q.DepthQuality] | None = None


def _landmark_model_points(model: package.MorphableModel, s: Settings):
    """Model-side landmark points shared by all views: (vertex ids (L, 3), bary (L, 3),
    base weight (L,), source: list of ("p68", j) / ("mp", i))."""
    lm68 = np.asarray(model.vertex_sets["landmarks68"])
    inner = np.arange(17, 68)
    idx = [np.stack([lm68[inner]] * 3, 1)]
    bary = [np.tile([1.0, 0.0, 0.0], (len(inner), 1))]
    w = [np.where(inner >= 27, s.landmark_inner_weight, 1.0)]
    src = [("p68", int(j)) for j in inner]
    table = LM.mediapipe_table()
    contour_mp = set(table["to_multipie68"][:17])
    rows = [p for p in table["points"] if p["spread_mm"] <= s.mediapipe_max_spread_mm and p["index"] not in contour_mp]
    # the table's triangles index the ICT topology (any package with that layout shares it)
    if rows and s.mediapipe_weight > 0 and table.get("model_vertices") == model.n_vertices:
        tri = np.asarray(model.triangles)[[p["triangle"] for p in rows]]
        region = np.zeros(model.n_vertices)
        for name in ("nose", "mouth", "eyes"):
            if name in model.regions:
                region = np.maximum(region, model.regions[name])
        inner_w = np.where(region[tri].mean(1) > 0.5, s.landmark_inner_weight, 1.0)
        spread = np.array([p["spread_mm"] for p in rows])
        idx.append(tri)
        bary.append(np.array([p["bary"] for p in rows], np.float64))
        w.append(s.mediapipe_weight * inner_w * (1.0 - 0.5 * spread / s.mediapipe_max_spread_mm))
        src += [("mp", int(p["index"])) for p in rows]
    return np.concatenate(idx), np.concatenate(bary), np.concatenate(w), src


def setup(views: list[C.ViewCrop], model: package.MorphableModel, s: Settings, device: torch.device,
          n_components: int, dq: list[Q.DepthQuality]) -> Problem:
    """The renderer's and the losses' constants of the views; ``dq``: their depth qualities
    (``geometry_worker.prepare``'s)."""
    ft = model.face_triangles()
    tris_full = np.asarray(model.triangles)[ft]
    lm_idx, lm_bary, lm_w0, lm_src = _landmark_model_points(model, s)
    jaw = np.concatenate(LM.jaw_polyline(model.vertex_sets))
    # occluding-contour candidates: face vertices below the eyes (the outline is jaw and cheek)
    face_v = np.unique(tris_full)
    eye_y = model.mean[np.asarray(model.vertex_sets["landmarks68"])[36:48], 1].mean()
    cand_full = np.union1d(face_v[model.mean[face_v, 1] < eye_y + 0.01], jaw)
    sub = np.unique(np.concatenate([face_v, lm_idx.ravel(), cand_full]))
    remap = np.full(model.n_vertices, -1, np.int64)
    remap[sub] = np.arange(len(sub))

    f32 = dict(dtype=torch.float32, device=device)
    mean = torch.tensor(np.asarray(model.mean, np.float32)[sub], **f32)
    basis = torch.tensor(np.ascontiguousarray(model.identity[:n_components][:, sub], np.float32), **f32).contiguous()
    expr = None
    if s.expressions:
        names = model.expression_names
        missing = [e for e in s.expressions if e not in names]
        if missing:
            raise ValueError(f"expressions not in the model: {missing}")
        ids = [names.index(e) for e in s.expressions]
        expr = torch.tensor(np.ascontiguousarray(model.expressions[ids][:, sub], np.float32), **f32).contiguous()

    B, S = len(views), s.crop_size
    lm_obs = np.full((B, len(lm_src), 2), np.nan)
    kind = np.array([k for k, _ in lm_src])
    src_id = np.array([i for _, i in lm_src], np.int64)
    is68, ismp = kind == "p68", kind == "mp"
    for b, v in enumerate(views):
        lm_obs[b, is68] = v.p68[src_id[is68]]
        if v.mp is not None:
            lm_obs[b, ismp] = v.mp[src_id[ismp]]
    ok = np.isfinite(lm_obs).all(-1)
    lm_w = np.where(ok, lm_w0[None], 0.0)
    contour_obs = np.stack([v.p68[:17] for v in views])

    def flat(a):
        return torch.tensor(np.concatenate([np.asarray(x, np.float32).reshape(S * S, -1) for x in a]), **f32)

    clip = [np.full((S, S), s.depth_clip_mm2.get(v.group, s.depth_clip_mm2.get("default", 16.0))) for v in views]
    poses = np.stack([v.pose for v in views])
    R0, t0 = poses[:, :3, :3], poses[:, :3, 3]
    centre_model = model.mean[face_v].mean(0)
    no_hair = [np.ones((S, S), bool) if v.hair_zone is None else ~v.hair_zone for v in views]
    scale = [np.full((S, S), Q.depth_weight(q, s.depth_noise_reference_mm)) for q in dq]
    return Problem(
        views=views, size=S, sub=sub, mean=mean, basis=basis, expr=expr,
        tris=torch.tensor(remap[tris_full], dtype=torch.long, device=device),
        tri_uv=torch.tensor(np.asarray(model.uv, np.float32)[np.asarray(model.triangle_uv)[ft]], **f32),
        lm_idx=torch.tensor(remap[lm_idx], dtype=torch.long, device=device),
        lm_bary=torch.tensor(lm_bary, **f32),
        lm_obs=torch.tensor(np.nan_to_num(lm_obs) * (300.0 / S), **f32),
        lm_w=torch.tensor(lm_w, **f32),
        contour_obs=torch.tensor(contour_obs, **f32),
        contour_cand=remap[cand_full],
        intr=torch.tensor(np.stack([v.intrinsics for v in views]), **f32),
        obs_rgb=flat([v.rgb for v in views]),
        obs_depth=flat([v.depth for v in views])[:, 0],
        w_photo=flat([v.photo_mask & keep for v, keep in zip(views, no_hair)])[:, 0],
        w_depth=flat([(v.depth > 0) & v.face_mask & keep for v, keep in zip(views, no_hair)])[:, 0],
        clip=flat(clip)[:, 0],
        centre=torch.tensor(np.einsum("bij,j->bi", R0, centre_model) + t0, **f32),
        R0=torch.tensor(R0, **f32), t0=torch.tensor(t0, **f32),
        rays=D.pixel_rays(torch.tensor(np.stack([v.intrinsics for v in views]), **f32), S, S),
        depth_scale=flat(scale)[:, 0], depth_quality=dq)


# --- parameters ------------------------------------------------------------------------------

class Params(torch.nn.Module):
    def __init__(self, identity: np.ndarray, albedo: np.ndarray | None, n_views: int, n_expr: int,
                 device: torch.device):
        super().__init__()
        f32 = dict(dtype=torch.float32, device=device)
        self.identity = torch.nn.Parameter(torch.tensor(identity, **f32))
        self.albedo = torch.nn.Parameter(torch.tensor(albedo if albedo is not None else np.zeros(0), **f32))
        self.sh = torch.nn.Parameter(D.ambient_sh(n_views, device=device))
        self.rotation = torch.nn.Parameter(torch.zeros(n_views, 3, **f32))
        self.translation = torch.nn.Parameter(torch.zeros(n_views, 3, **f32))
        self.expression = torch.nn.Parameter(torch.zeros(n_views, n_expr, **f32))


def camera_vertices(pb: Problem, p: Params) -> torch.Tensor:
    """(B, n, 3) camera-frame vertices of the current parameters."""
    n = pb.mean.shape[0]
    # matrix-vector products (einsum picked a slow strided path here: 30 ms vs < 1 ms)
    V = pb.mean + (p.identity[None] @ pb.basis.view(len(p.identity), -1)).view(n, 3)
    V = V.expand(len(pb.views), -1, -1)
    if pb.expr is not None:
        V = V + (p.expression @ pb.expr.view(pb.expr.shape[0], -1)).view(-1, n, 3)
    Xc = V @ pb.R0.transpose(1, 2) + pb.t0[:, None]                    # fit-init pose
    R = rodrigues(p.rotation)
    return (Xc - pb.centre[:, None]) @ R.transpose(1, 2) + pb.centre[:, None] + p.translation[:, None]


def pose_matrices(pb: Problem, p: Params) -> np.ndarray:
    """(B, 4, 4) model -> camera of the current parameters."""
    with torch.no_grad():
        R = rodrigues(p.rotation)
        Rm = R @ pb.R0
        t = (R @ (pb.t0 - pb.centre)[..., None])[..., 0] + pb.centre + p.translation
    T = np.tile(np.eye(4), (len(pb.views), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = Rm.cpu().numpy(), t.cpu().numpy()
    return T


def set_poses(pb: Problem, p: Params, T: np.ndarray) -> None:
    """Write (B, 4, 4) model -> camera poses into the pose parameters (inverse of pose_matrices)."""
    import cv2
    R0, t0, c = pb.R0.cpu().numpy().astype(np.float64), pb.t0.cpu().numpy(), pb.centre.cpu().numpy()
    Rd = T[:, :3, :3] @ R0.transpose(0, 2, 1)
    w = np.stack([cv2.Rodrigues(r)[0][:, 0] for r in Rd])
    tr = T[:, :3, 3] - np.einsum("bij,bj->bi", Rd, t0 - c) - c
    with torch.no_grad():
        p.rotation.copy_(torch.as_tensor(w, dtype=p.rotation.dtype))
        p.translation.copy_(torch.as_tensor(tr, dtype=p.translation.dtype))


def _camera_normals(pb: Problem, p: Params, Vc: torch.Tensor) -> torch.Tensor:
    """(B, n, 3) vertex normals in each camera. Without per-view expressions the shape is
    shared, so its normals are computed once and rotated (4x less work for 4 views)."""
    if pb.expr is not None:
        return D.vertex_normals(Vc, pb.tris)
    n = pb.mean.shape[0]
    V = pb.mean + (p.identity[None] @ pb.basis.view(len(p.identity), -1)).view(n, 3)
    N = D.vertex_normals(V[None], pb.tris)[0]
    R = rodrigues(p.rotation) @ pb.R0
    return N @ R.transpose(1, 2)


def project(X: torch.Tensor, intr: torch.Tensor) -> torch.Tensor:
    """(B, L, 3) camera points -> (B, L, 2) pixels (depth clamped: behind-camera points stay finite)."""
    z = X[..., 2].clamp_min(1e-3)
    return torch.stack([intr[:, None, 0] * X[..., 0] / z + intr[:, None, 2],
                        intr[:, None, 1] * X[..., 1] / z + intr[:, None, 3]], dim=-1)


# --- dynamic contour and landmark visibility ------------------------------------------------

@dataclass
class Contour:
    idx: torch.Tensor     # (B, 17) long into sub (0 where unmatched)
    w: torch.Tensor       # (B, 17)


def refresh(pb: Problem, Vc: torch.Tensor, s: Settings) -> tuple[Contour, torch.Tensor]:
    """Re-match the jaw contour and recompute landmark visibility on the current shape.

    Vc: (B, n, 3) camera vertices (detached). Returns the contour matches and the landmark
    weights (B, L) with points facing away from the camera switched off.
    """
    with torch.no_grad():
        N = D.vertex_normals(Vc, pb.tris)
        ray = Vc / Vc.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        cosv = (N * ray).sum(-1)                                       # (B, n): < 0 faces the camera
        # landmarks: model point normal from its corners
        lm_cos = (cosv[:, pb.lm_idx] * pb.lm_bary).sum(-1)
        lm_w = pb.lm_w * (lm_cos < 0.1).to(pb.lm_w.dtype)
        cand = torch.as_tensor(pb.contour_cand, device=Vc.device)
        sil = cosv[:, cand].abs() < 0.25                               # (B, Q) near-silhouette
        px = project(Vc[:, cand], pb.intr)                             # (B, Q, 2)
        d = (pb.contour_obs[:, :, None] - px[:, None]).norm(dim=-1)    # (B, 17, Q)
        d = torch.where(sil[:, None], d, torch.full_like(d, float("inf")))
        best, arg = d.min(-1)
        ok = torch.isfinite(pb.contour_obs).all(-1) & (best < s.contour_gate * pb.size)
        return Contour(cand[arg].where(ok, torch.zeros_like(arg)), ok.to(pb.lm_w.dtype)), lm_w


# --- identity network -------------------------------------------------------------------------

class IdentityTerm:
    """SFace (or another registered network) on the front view: the input's embedding once,
    the render composited over the input on demand. Facial hair (``ViewCrop.hair_mask``) stays
    the input's in the composite: it stands in front of the skin the model renders."""

    def __init__(self, view: C.ViewCrop, name: str, device: torch.device):
        from ..identity import align, load_network

        self.net = load_network(name)
        self.size = self.net.input_size
        pts5 = self._five(view, align)
        self.M = torch.tensor(align.alignment_matrix(pts5, self.size)[None], dtype=torch.float32, device=device)
        self.align = align
        # the network runs where its weights are (CPU); renders travel there and back
        self.device = device
        self.image = torch.tensor(view.srgb, dtype=torch.float32, device=device).permute(2, 0, 1)[None]
        hair = np.zeros(view.srgb.shape[:2], bool) if view.hair_mask is None else view.hair_mask
        self.skin = torch.tensor(~hair, dtype=torch.float32, device=device)
        with torch.no_grad():
            self.target = self._embed(align.warp(self.image, self.M, self.size))

    def _embed(self, x: torch.Tensor) -> torch.Tensor:
        return self.net.embed(x.cpu()).to(self.device)

    @staticmethod
    def _five(view: C.ViewCrop, align) -> np.ndarray:
        if view.mp is not None:
            return align.five_points(view.mp)
        p = view.p68
        return np.stack([p[36:42].mean(0), p[42:48].mean(0), p[30], p[48], p[54]])

    def embed_render(self, rgb: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """rgb (S, S, 3) linear render, mask (S, S) -> (1, D) embedding of the composite."""
        m = (mask.to(rgb.dtype) * self.skin.to(rgb.dtype))[None, None]
        comp = srgb_encode(rgb).permute(2, 0, 1)[None] * m + self.image * (1 - m)
        return self._embed(self.align.warp(comp, self.M, self.size))

    def cosine(self, rgb: torch.Tensor, mask: torch.Tensor) -> float:
        with torch.no_grad():
            e = self.embed_render(rgb, mask)
            return float((e * self.target).sum() / (e.norm() * self.target.norm()).clamp_min(1e-12))


# --- the loop --------------------------------------------------------------------------------

@dataclass
class Result:
    params: Params
    poses: np.ndarray                    # (B, 4, 4)
    history: dict[str, list[float]]
    timings: dict[str, float]
    final: dict[str, float]
    renders: D.Render
    projected: np.ndarray                # (B, L, 2) crop px of the model landmarks
    lm_weight: np.ndarray                # (B, L)
    identity_cosine: dict[str, float | None]
    notes: list[str]
    refine: dict | None = None           # depth refinement diagnostics (None: not run)
    projected_init: np.ndarray | None = None   # (B, L, 2) crop px of the model landmarks at fit-init's parameters
    lm_weight_init: np.ndarray | None = None   # (B, L)
    identity_offset: np.ndarray | None = None  # (N, 3) per-vertex offset of the neutral (fitting.vertex_refine)
    vertex_refine: dict | None = None          # its diagnostics (None: not run)
    schedule: str = "joint"                    # "joint" (optimise) or "geometry-first": what the history holds


def _albedo_map(alb_mean, alb_basis, p: Params) -> torch.Tensor | None:
    if alb_mean is None:
        return None
    if alb_basis is None or len(p.albedo) == 0:
        return alb_mean
    return alb_mean + (p.albedo[None] @ alb_basis.view(len(p.albedo), -1)).view(alb_mean.shape)


def _losses(pb: Problem, p: Params, s: Settings, texture, contour: Contour, lm_w: torch.Tensor,
            vis: np.ndarray, need_render: bool, timers: dict) -> tuple[dict[str, torch.Tensor], D.Render | None, torch.Tensor]:
    W = s.weights
    t0 = timers.start()
    Vc = camera_vertices(pb, p)
    r = None
    terms: dict[str, torch.Tensor] = {}
    zero = Vc.new_zeros(())
    if need_render or W.rgb > 0 or W.depth > 0:
        want = None
        if not need_render:     # only the pixels some loss reads
            want = (pb.w_photo > 0) if W.rgb > 0 else torch.zeros_like(pb.w_photo, dtype=torch.bool)
            if W.depth > 0:
                want = want | (pb.w_depth > 0)
            want = want.view(len(pb.views), pb.size, pb.size)
        frags = D.fragments(Vc, pb.tris, pb.intr, vis, pixel_mask=want, rays=pb.rays)
        flat = frags.view * (pb.size * pb.size) + frags.pixel
        if W.rgb > 0 or need_render:
            normals = D.interpolate_vertex(_camera_normals(pb, p, Vc), pb.tris, frags)
            if texture is not None:
                alb = D.sample_texture(texture, D.interpolate_corner(pb.tri_uv, frags))
            else:
                alb = torch.full((len(flat), 3), 0.5, dtype=Vc.dtype, device=Vc.device)
            col = D.shade(alb, normals, p.sh, frags.view)
            terms["rgb"] = Lo.photometric(col, pb.obs_rgb[flat], pb.w_photo[flat])
            if need_render:
                r = D.Render(frags.scatter(col), frags.scatter(frags.depth[:, None])[..., 0], frags.mask(), frags)
        if W.depth > 0 or need_render:
            terms["depth"] = Lo.truncated_depth(frags.depth, pb.obs_depth[flat], pb.w_depth[flat], pb.clip[flat],
                                                s.depth_norm, None if pb.depth_scale is None else pb.depth_scale[flat])
    # landmarks (fixed + contour), in 300-px crop units
    X = (Vc[:, pb.lm_idx] * pb.lm_bary[None, ..., None]).sum(2)
    proj = project(X, pb.intr) * (300.0 / pb.size)
    cproj = project(Vc.gather(1, contour.idx[..., None].expand(-1, -1, 3)), pb.intr) * (300.0 / pb.size)
    cobs = torch.nan_to_num(pb.contour_obs) * (300.0 / pb.size)
    terms["landmarks"] = Lo.landmarks(torch.cat([proj, cproj], 1).reshape(-1, 2),
                                      torch.cat([pb.lm_obs, cobs], 1).reshape(-1, 2),
                                      torch.cat([lm_w, contour.w * s.contour_weight], 1).reshape(-1))
    terms["shape_reg"] = Lo.ridge(p.identity)
    terms["albedo_reg"] = Lo.ridge(p.albedo) if len(p.albedo) else zero
    terms["expression_reg"] = Lo.ridge(p.expression) if p.expression.numel() else zero
    terms["_proj"] = proj.detach()
    timers.add("forward", t0)
    return terms, r, Vc


def _adam_step(opt, params: list, total: torch.Tensor, id_grads: list | None, grad_clip: float,
               timers: "Timers") -> tuple[float, float]:
    """Backward of ``total`` plus the identity term's gradients computed apart (``id_grads``, or
    None), clipped, then one optimiser step; returns the step timer's start (the caller adds
    what it does after the step to that time)."""
    tb = timers.start()
    opt.zero_grad()
    if total.requires_grad:
        total.backward()
    for q in params:
        if q.grad is None:
            q.grad = torch.zeros_like(q)
    if id_grads is not None:
        for q, g in zip(params, id_grads):
            q.grad.add_(g)
    timers.add("backward", tb)
    ts = timers.start()
    if grad_clip > 0:
        torch.nn.utils.clip_grad_value_(params, grad_clip)
    opt.step()
    return ts


def optimise(pb: Problem, p: Params, s: Settings, alb_mean, alb_basis, ident: IdentityTerm | None,
             progress=None, refine=None) -> Result:
    """The Adam loop; ``refine(identity (K,), poses (B, 4, 4), expressions (B, E)) -> (identity,
    poses, info, shared expression (E,) or None)``, when given, runs once after the last step,
    before the final render and losses."""
    W = s.weights
    refine_info = None
    notes: list[str] = []
    groups = [{"params": [p.identity, p.expression], "lr": s.lr},
              {"params": [p.albedo], "lr": s.lr},
              {"params": [p.sh], "lr": s.sh_lr},
              {"params": [p.rotation], "lr": s.rotation_lr},
              {"params": [p.translation], "lr": s.translation_lr}]
    opt = Adam(groups, gamma=s.lr_decay, decay_every=s.lr_decay_every)
    params = [p.identity, p.expression, p.albedo, p.sh, p.rotation, p.translation]
    timers = Timers()
    history: dict[str, list[float]] = {k: [] for k in (*LOSS_NAMES, "total")}
    id_grads = None
    use_id = ident is not None and W.identity > 0
    front = next((i for i, v in enumerate(pb.views) if v.group == "front"), 0)
    weights = {k: getattr(W, k) for k in LOSS_NAMES}
    cos: dict[str, float | None] = {"init": None, "final": None}
    t_all = timers.start()
    contour = lm_w = None
    tris_np = pb.tris.cpu().numpy()
    for it in range(s.iterations + 1):
        last = it == s.iterations
        if last and refine is not None:
            tr = timers.start()
            c_new, T_new, refine_info, e_new = refine(p.identity.detach().cpu().numpy().astype(np.float64),
                                                      pose_matrices(pb, p), p.expression.detach().cpu().numpy())
            with torch.no_grad():
                p.identity.copy_(torch.as_tensor(c_new, dtype=p.identity.dtype))
                if e_new is not None:             # the refined shared expression, in every view
                    p.expression.copy_(torch.as_tensor(e_new, dtype=p.expression.dtype).expand_as(p.expression))
            set_poses(pb, p, T_new)
            contour = None                      # re-match the contour on the refined shape
            timers.add("refine", tr)
        with torch.no_grad():
            Vd = camera_vertices(pb, p)
        if it % s.refresh_every == 0 or contour is None:
            tr = timers.start()
            contour, lm_w = refresh(pb, Vd, s)
            timers.add("refresh", tr)
        t1 = timers.start()
        vis = D.rasterize(Vd, tris_np, pb.intr, pb.size, pb.size)
        timers.add("visibility", t1)
        texture = _albedo_map(alb_mean, alb_basis, p)
        do_id = ident is not None and (it == 0 or last or (use_id and it % s.identity_every == 0))
        terms, r, _ = _losses(pb, p, s, texture, contour, lm_w, vis, need_render=do_id or last, timers=timers)
        proj = terms.pop("_proj")
        if it == 0:
            proj0, lm_w0 = proj.cpu().numpy() * (pb.size / 300.0), lm_w.cpu().numpy()
        if do_id:
            ti = timers.start()
            rgb = r.rgb[front]
            if it == 0:
                cos["init"] = ident.cosine(rgb, r.mask[front])
            if last:
                cos["final"] = ident.cosine(rgb, r.mask[front])
            if use_id and not last:
                e = ident.embed_render(rgb, r.mask[front])
                lid = Lo.identity(e, ident.target)
                terms["identity"] = lid
                g = torch.autograd.grad(W.identity * lid, params, retain_graph=True, allow_unused=True)
                id_grads = [torch.zeros_like(q) if gi is None else gi.detach() for q, gi in zip(params, g)]
            timers.add("identity", ti)
        total = sum(weights[k] * v for k, v in terms.items() if k != "identity" and weights.get(k, 0) > 0)
        if not torch.is_tensor(total):
            total = torch.zeros((), requires_grad=True)
        for k in LOSS_NAMES:
            if k in terms:
                history[k].append(float(terms[k].detach()))
            elif k == "identity" and history[k]:       # the stale value still in use
                history[k].append(history[k][-1])
            else:
                history[k].append(float("nan"))
        id_val = history["identity"][-1] if use_id and math.isfinite(history["identity"][-1]) else 0.0
        history["total"].append(float(total.detach()) + W.identity * id_val)
        if last:
            final = {k: history[k][-1] for k in (*LOSS_NAMES, "total")}
            renders, projected = r, proj
            break
        ts = _adam_step(opt, params, total, id_grads, s.grad_clip, timers)
        if p.expression.numel():              # blendshape weights are >= 0: a negative smile is identity
            with torch.no_grad():
                p.expression.clamp_(min=0.0)
        timers.add("step", ts)
        if progress is not None:
            progress(it, history)
    timers.add("loop", t_all)
    timers["iterations"] = float(s.iterations)
    if not use_id and W.identity > 0:
        notes.append("identity loss requested but no identity network is available: term skipped")
    return Result(p, pose_matrices(pb, p), history, dict(timers), final, renders, projected.cpu().numpy() * (pb.size / 300.0),
                  lm_w.cpu().numpy(), cos, notes, refine_info, proj0, lm_w0)


# --- the geometry-first schedule (the default) --------------------------------------------------

def _pixels(pb: Problem, p: Params, alb_mean, alb_basis, vis: np.ndarray, whole_view: int | None):
    """The constants of ``fitting.appearance`` on the current (fixed) geometry: the fragments
    of the photometric mask's covered pixels (and all covered pixels of view ``whole_view``,
    which the identity network sees), each one's SH basis (M, 9) of its unit normal, albedo
    mean (M, 3) and modes (M, 3, K) sampled at its UV (None without an albedo model), observed
    colour (M, 3), photometric weight (M,), and the fragments per view."""
    with torch.no_grad():
        Vd = camera_vertices(pb, p)
        want = (pb.w_photo > 0).view(len(pb.views), pb.size, pb.size)
        if whole_view is not None:
            want[whole_view] = True
        frags = D.fragments(Vd, pb.tris, pb.intr, vis, pixel_mask=want, rays=pb.rays)
        nrm = D.interpolate_vertex(_camera_normals(pb, p, Vd), pb.tris, frags)
        basis9 = D.sh_basis(nrm / nrm.norm(dim=-1, keepdim=True).clamp_min(1e-20))
        m = len(frags.view)
        basis_px = None
        if alb_mean is None:
            mean_px = torch.full((m, 3), 0.5, dtype=Vd.dtype, device=Vd.device)
        else:
            uv = D.interpolate_corner(pb.tri_uv, frags)
            mean_px = D.sample_texture(alb_mean, uv)
            if alb_basis is not None and len(p.albedo):
                k, _, r, _ = alb_basis.shape       # the map is linear in the texels: sample the modes
                basis_px = D.sample_texture(alb_basis.reshape(k * 3, r, r), uv).reshape(m, k, 3).transpose(1, 2).contiguous()
        flat = frags.view * (pb.size * pb.size) + frags.pixel
        counts = torch.bincount(frags.view, minlength=len(pb.views)).tolist()
        return frags, basis9, mean_px, basis_px, pb.obs_rgb[flat], pb.w_photo[flat], counts


def optimise_geometry_first(pb: Problem, p: Params, s: Settings, alb_mean, alb_basis, ident: IdentityTerm | None,
                            geometry, progress=None, on_geometry=None) -> Result | None:
    """The default schedule (``Settings.geometry_first``), three phases on the same objective:

    1. geometry: ``geometry() -> (identity (K,), poses (B, 4, 4), info, shared expression or
       None)``, the depth refinement with every view's pose free, from fit-init's parameters
       (``geometry_worker.geometry_start``; Gauss-Newton reaches the depth's optimum, which
       Adam's 150 steps did not); then ``on_geometry(poses, identity)`` with the values the
       parameters hold (they stay fixed from here on);
    2. appearance, solved: albedo and light by alternating IRLS on the fixed geometry
       (``appearance.solve``; photometric term + albedo prior);
    3. appearance, polished: ``geometry_first.iterations`` Adam steps on albedo and light with
       every term (the identity network's gradient refreshed every ``identity_every`` steps).

    History: fit-init's parameters, after phases 1-2, every Adam step, the final evaluation
    (depth, landmark and prior terms are constant in phase 3). Returns None, parameters
    untouched, when the geometry step could not run (the caller then runs ``optimise``)."""
    W, g = s.weights, s.geometry_first
    weights = {k: getattr(W, k) for k in LOSS_NAMES}
    timers = Timers()
    history: dict[str, list[float]] = {k: [] for k in (*LOSS_NAMES, "total")}
    cos: dict[str, float | None] = {"init": None, "final": None}
    use_id = ident is not None and W.identity > 0
    front = next((i for i, v in enumerate(pb.views) if v.group == "front"), 0)
    tris_np = pb.tris.cpu().numpy()
    t_all = timers.start()

    geometry_cache: dict = {}

    def evaluate(final: bool, identity: bool = True):
        """Every term at the current parameters, with the render (no gradients); pixel terms
        at weight 0 are reported only in the final evaluation, as in ``optimise``. Visibility
        and the contour match are kept while the geometry stays (phases 2 and 3)."""
        with torch.no_grad():
            if not geometry_cache:
                tr = timers.start()
                Vd = camera_vertices(pb, p)
                geometry_cache["contour"], geometry_cache["lm_w"] = refresh(pb, Vd, s)
                timers.add("refresh", tr)
                tv = timers.start()
                geometry_cache["vis"] = D.rasterize(Vd, tris_np, pb.intr, pb.size, pb.size)
                timers.add("visibility", tv)
            vis, contour, lm_w = geometry_cache["vis"], geometry_cache["contour"], geometry_cache["lm_w"]
            terms, r, _ = _losses(pb, p, s, _albedo_map(alb_mean, alb_basis, p), contour, lm_w, vis,
                                  need_render=True, timers=timers)
            proj = terms.pop("_proj")
            c = None
            if ident is not None and identity:
                ti = timers.start()
                e = ident.embed_render(r.rgb[front], r.mask[front])    # one forward: loss and cosine
                c = float((e * ident.target).sum() / (e.norm() * ident.target.norm()).clamp_min(1e-12))
                if use_id:
                    terms["identity"] = Lo.identity(e, ident.target)
                timers.add("identity", ti)
        vals = {k: float(v) for k, v in terms.items() if final or k not in ("rgb", "depth") or weights[k] > 0}
        return vals, r, proj, lm_w, vis, c

    def record(vals: dict[str, float]) -> None:
        for k in LOSS_NAMES:
            if k in vals:
                history[k].append(vals[k])
            elif k == "identity" and history[k]:       # the stale value still in use
                history[k].append(history[k][-1])
            else:
                history[k].append(float("nan"))
        history["total"].append(sum(weights[k] * history[k][-1] for k in LOSS_NAMES
                                    if weights[k] > 0 and math.isfinite(history[k][-1])))

    vals, _, proj0, lm_w0, _, cos["init"] = evaluate(final=False)
    proj0, lm_w0 = proj0.cpu().numpy() * (pb.size / 300.0), lm_w0.cpu().numpy()
    record(vals)

    # 1. geometry
    tr = timers.start()
    c_new, T_new, refine_info, e_new = geometry()
    timers.add("refine", tr)
    if refine_info is None:
        return None
    with torch.no_grad():
        p.identity.copy_(torch.as_tensor(c_new, dtype=p.identity.dtype))
        if e_new is not None:
            p.expression.copy_(torch.as_tensor(e_new, dtype=p.expression.dtype).expand_as(p.expression))
    set_poses(pb, p, T_new)
    if on_geometry is not None:
        on_geometry(pose_matrices(pb, p), p.identity.detach().cpu().numpy().astype(np.float64))
    geometry_cache.clear()

    # 2. appearance on the fixed geometry, solved
    vals, r, *_ = evaluate(final=False, identity=False)       # at the new geometry, fit-init's appearance
    ts = timers.start()
    frags, basis9, mean_px, basis_px, obs, wpx, counts = _pixels(pb, p, alb_mean, alb_basis, geometry_cache["vis"],
                                                                 front if use_id else None)
    if W.rgb > 0 and g.solve_iterations > 0:
        a, sh, _ = A.solve(mean_px, basis_px, p.albedo.detach(), basis9, p.sh.detach(), counts, obs, wpx,
                           W.rgb, W.albedo_reg, g.solve_iterations)
        with torch.no_grad():
            p.albedo.copy_(a)
            p.sh.copy_(sh)
    timers.add("solve", ts)
    fixed = {k: vals[k] for k in ("depth", "landmarks", "shape_reg", "expression_reg") if k in vals}
    solved = dict(fixed)
    with torch.no_grad():
        if W.rgb > 0:
            solved["rgb"] = float(Lo.photometric(A.colour(mean_px, basis_px, p.albedo, basis9, p.sh, counts), obs, wpx))
        if len(p.albedo):
            solved["albedo_reg"] = float(Lo.ridge(p.albedo))
    record(solved)

    # 3. appearance, polished with the whole objective
    params = [p.albedo, p.sh]
    opt = Adam([{"params": [p.albedo], "lr": s.lr * g.lr_scale}, {"params": [p.sh], "lr": s.sh_lr * g.lr_scale}],
               gamma=s.lr_decay, decay_every=s.lr_decay_every)
    lo = sum(counts[:front])
    front_px, front_rows = frags.pixel[lo:lo + counts[front]], slice(lo, lo + counts[front])
    front_mask = r.mask[front]
    id_grads = None
    for it in range(g.iterations):
        tf = timers.start()
        col = A.colour(mean_px, basis_px, p.albedo, basis9, p.sh, counts)
        terms: dict[str, torch.Tensor] = {}
        total = col.new_zeros(())
        if W.rgb > 0:
            terms["rgb"] = Lo.photometric(col, obs, wpx)
            total = total + W.rgb * terms["rgb"]
        if len(p.albedo):
            terms["albedo_reg"] = Lo.ridge(p.albedo)
            total = total + W.albedo_reg * terms["albedo_reg"]
        timers.add("forward", tf)
        if use_id and it % g.identity_every == 0:
            ti = timers.start()
            img = col.new_zeros(pb.size * pb.size, 3).index_put((front_px,), col[front_rows]).view(pb.size, pb.size, 3)
            lid = Lo.identity(ident.embed_render(img, front_mask), ident.target)
            terms["identity"] = lid
            gr = torch.autograd.grad(W.identity * lid, params, retain_graph=True, allow_unused=True)
            id_grads = [torch.zeros_like(q) if gi is None else gi.detach() for q, gi in zip(params, gr)]
            timers.add("identity", ti)
        record({**fixed, **{k: float(v.detach()) for k, v in terms.items()}})
        tst = _adam_step(opt, params, total, id_grads, s.grad_clip, timers)
        timers.add("step", tst)
        if progress is not None:
            progress(it, history)

    vals, renders, proj, lm_w, _, cos["final"] = evaluate(final=True)
    record(vals)
    final = {k: history[k][-1] for k in (*LOSS_NAMES, "total")}
    timers.add("loop", t_all)
    timers["iterations"] = float(g.iterations)
    return Result(p, pose_matrices(pb, p), history, dict(timers), final, renders, proj.cpu().numpy() * (pb.size / 300.0),
                  lm_w.cpu().numpy(), cos, [], refine_info, proj0, lm_w0, schedule="geometry-first")


# --- the stage ---------------------------------------------------------------------------------

def run(views_dir: Path, init_dir: Path, out: Path, model_dir: Path, albedo_dir: Path | None,
        s: Settings, progress=None, worker: GW.GeometryWorker | None = None,
        prepared: tuple[GW.Inputs, list[Q.DepthQuality]] | None = None) -> dict:
    """Run the optimisation and write OUT atomically (layout: ``stages/optimize.py``).
    ``worker``: a ``geometry_worker.GeometryWorker`` on the same model and settings (the stage
    starts it before importing torch), given the inputs here unless given already; closed
    here. ``prepared``: ``geometry_worker.prepare``'s result for these arguments (read here
    when None)."""
    try:
        if prepared is None:
            prepared = GW.prepare(Path(views_dir), Path(init_dir), Path(model_dir), s)
        if worker is not None:
            worker.start(Path(views_dir), *prepared)
        with GW.blas_context(s):
            return _run(views_dir, init_dir, out, model_dir, albedo_dir, s, prepared, progress, worker)
    finally:
        if worker is not None:
            worker.close()


def _run(views_dir: Path, init_dir: Path, out: Path, model_dir: Path, albedo_dir: Path | None,
         s: Settings, prepared: tuple[GW.Inputs, list[Q.DepthQuality]], progress=None,
         worker: GW.GeometryWorker | None = None) -> dict:
    from . import optimize_outputs as O

    t0 = time.perf_counter()
    if s.threads > 0:
        torch.set_num_threads(s.threads)
    try:
        device = torch_device(s.device)
    except ValueError as e:
        raise InputError(Path("settings: device"), str(e)) from None
    inputs, dq = prepared
    vdoc, idoc, views, notes, s, model = (inputs.vdoc, inputs.idoc, inputs.views, inputs.notes, inputs.settings,
                                          inputs.model)
    K, identity0 = inputs.n_components, inputs.identity0

    alb_mean = alb_basis = None
    alb = None
    albedo0 = None
    f32 = dict(dtype=torch.float32, device=device)
    if albedo_dir is not None:
        from ..albedo import model as albedo_model
        alb = albedo_model.load(albedo_dir)
        Ka = alb.n_components if s.albedo_components is None else min(s.albedo_components, alb.n_components)
        init_alb = (idoc.get("albedo") or {}).get("coefficients")
        albedo0 = _fit_vector(init_alb, Ka)
        mean_r, basis_r = O.resample_albedo(alb, Ka, s.albedo_resolution)
        alb_mean = torch.tensor(mean_r, **f32)
        alb_basis = torch.tensor(np.ascontiguousarray(basis_r), **f32).contiguous() if Ka else None
    else:
        tex = O.init_texture(Path(init_dir), idoc, s.albedo_resolution)
        if tex is not None:
            alb_mean = torch.tensor(tex, **f32)
        else:
            notes.append("no albedo model and no fit-init texture: grey albedo")
    try:
        pb = setup(views, model, s, device, K, dq)
    except ValueError as e:
        raise InputError(Path(model_dir), str(e)) from None
    params = Params(identity0, albedo0, len(views), 0 if pb.expr is None else pb.expr.shape[0], device)

    ident = None
    t_id = time.perf_counter()
    front = next((v for v in views if v.group == "front"), views[0])
    if s.weights.identity > 0 or s.report_identity:
        try:
            ident = IdentityTerm(front, s.identity_network, device)
        except (ImportError, FileNotFoundError, OSError, KeyError, ValueError, InputError) as e:
            if s.weights.identity > 0 and not s.identity_optional:
                raise InputError(s.identity_network, f"identity network cannot be loaded ({e}); "
                                 "--set weights.identity=0 or --set identity_optional=true runs without "
                                 "the identity loss") from None
            notes.append(f"identity network {s.identity_network!r} unavailable, identity loss off ({e})")
    t_ident = time.perf_counter() - t_id
    t_setup = time.perf_counter() - t0
    refine_fn = GW.make_refine(model, Path(views_dir), vdoc, views, s, dq, notes)
    res = None
    vertex_done = None
    if GW.geometry_first(s, views, refine_fn, notes):
        start = GW.geometry_start(inputs)
        if worker is not None:
            def geometry():
                r = worker.geometry(start, notes)
                return refine_fn(*start, views_move=True) if r is None else r   # the worker saw another plan
            on_geometry = worker.fixed
        else:
            def geometry():
                return refine_fn(*start, views_move=True)
            on_geometry = None
        res = optimise_geometry_first(pb, params, s, alb_mean, alb_basis, ident, geometry, progress=progress,
                                      on_geometry=on_geometry)
        if res is None:             # the depth refinement could not run (its note says why)
            notes.append("geometry first: no depth refinement, the joint Adam schedule instead")
            refine_fn = None
        elif worker is not None:
            tw = time.perf_counter()
            vertex_done = worker.vertex_refinement()
            res.timings["vertex_wait_s"] = time.perf_counter() - tw     # the stage idle, the worker not done
    if res is None:
        res = optimise(pb, params, s, alb_mean, alb_basis, ident, progress=progress, refine=refine_fn)
    tv = time.perf_counter()
    res.identity_offset, res.vertex_refine, vr_notes = vertex_done or GW.vertex_refinement(
        inputs, Path(views_dir), res.poses, res.params.identity.detach().cpu().numpy().astype(np.float64),
        pb.depth_quality, res.refine)
    res.timings["vertex_refine_s"] = time.perf_counter() - tv
    res.notes[:0] = notes + vr_notes
    res.timings["setup_s"] = t_setup
    res.timings["identity_setup_s"] = t_ident
    if worker is not None:
        res.timings.update(worker.timings)
    return O.write(out, Path(views_dir), Path(init_dir), Path(model_dir), albedo_dir, vdoc, idoc, model, alb, pb,
                   res, s, t0)
