"""A differentiable deferred renderer for CPU (numpy visibility + torch shading), CUDA-ready.

Two passes, as measured in ../shared/notes/offline-models-and-tools.md:

1. ``rasterize``: a z-buffer (``render.zbuffer``), not differentiable, gives the triangle id
   seen by every pixel (-1 = background) for B views. Triangles with a vertex behind the near plane
   are skipped and bounding boxes are clipped to the image, so vertices projecting anywhere
   (off-image, behind the camera, NaN) never crash it.
2. ``fragments``: for the covered pixels only, the pixel ray is intersected with its triangle
   in torch (Moller-Trumbore), giving perspective-correct barycentrics and depth as
   differentiable functions of the camera-space vertices. Everything else (normals, UVs,
   albedo, SH shading) is interpolated from those barycentrics, so gradients reach vertex
   positions, albedo and lighting. Visibility itself is piecewise constant: silhouettes give
   no gradient (the landmark and depth losses constrain the outline).

Plain functions over tensors (Kornia style). Conventions: cameras OpenCV (x right, y down,
z forward), pixel centres at integer coordinates, intrinsics as a (B, 4) tensor/array
(fx, fy, cx, cy); texture maps follow ``render.uv`` (row 0 = v 1, tile 0 covers u in [0, 1)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .sh import C0 as _C0, C1 as _C1, C2 as _C2, C3 as _C3, C4 as _C4
from .zbuffer import rasterize as _zbuffer

NEAR = 1e-3   # metres; triangles with a vertex closer than this (or behind) are not drawn

# --- visibility -------------------------------------------------------------------------------
# The numpy z-buffer: ~30 ms a 300 px view of the face; numba's (~4 ms) cost ~1 s to import and
# load from its cache in every optimize process, for two calls.

def rasterize(vertices: np.ndarray | torch.Tensor, triangles: np.ndarray, intrinsics: np.ndarray | torch.Tensor,
              height: int, width: int) -> np.ndarray:
    """Triangle id per pixel (B, H, W) int32, -1 where no triangle covers the pixel centre.

    vertices: (B, N, 3) camera-frame positions, metres (detached if a tensor); triangles:
    (F, 3) int; intrinsics: (B, 4) fx, fy, cx, cy. Back faces are drawn too (a closed face
    mask is never seen from behind in a selfie; culling would punch holes where winding flips).
    """
    v = _numpy(vertices, np.float64)
    k = _numpy(intrinsics, np.float64)
    if v.ndim != 3 or v.shape[2] != 3 or k.shape != (v.shape[0], 4):
        raise ValueError(f"expected vertices (B, N, 3) and intrinsics (B, 4), got {v.shape} and {k.shape}")
    t = np.asarray(triangles, np.int64)
    out = np.full((v.shape[0], height, width), -1, np.int32)
    for b in range(v.shape[0]):
        z = v[b, :, 2]
        near = z > NEAR                              # also false for NaN
        zs = np.where(near, z, 1.0)
        xy = np.stack([k[b, 0] * v[b, :, 0] / zs + k[b, 2], k[b, 1] * v[b, :, 1] / zs + k[b, 3]], axis=1)
        good = near & np.isfinite(xy).all(axis=1)   # corners behind the near plane or NaN: not drawn
        drawn = np.flatnonzero(good[t].all(axis=1))
        xy[~good] = 0.0
        frags = _zbuffer(xy, t[drawn], width, height, depth=zs)
        hit = frags.triangle >= 0
        out[b][hit] = drawn[frags.triangle[hit]]
    return out


def _numpy(x, dtype) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype)


# --- differentiable fragments (torch) --------------------------------------------------------

@dataclass
class Fragments:
    """The M covered pixels of B views of (H, W).

    view: (M,) long view index; pixel: (M,) long flat index y * W + x within the view;
    triangle: (M,) long; bary: (M, 3) perspective-correct barycentrics; depth: (M,) z along
    the optical axis, metres (bary and depth differentiable w.r.t. the vertices); rows: (M,)
    view * F + triangle (into per-view triangle tables).
    """

    view: torch.Tensor
    pixel: torch.Tensor
    triangle: torch.Tensor
    bary: torch.Tensor
    depth: torch.Tensor
    shape: tuple[int, int, int]           # (B, H, W)
    rows: torch.Tensor                    # (M,) view * F + triangle

    def scatter(self, values: torch.Tensor, fill: float = 0.0) -> torch.Tensor:
        """Per-fragment values (M, C) -> images (B, H, W, C) (differentiable)."""
        b, h, w = self.shape
        out = values.new_full((b * h * w, values.shape[-1]), fill)
        out = out.index_put((self.view * (h * w) + self.pixel,), values)
        return out.view(b, h, w, -1)

    def mask(self) -> torch.Tensor:
        """(B, H, W) bool: covered pixels."""
        b, h, w = self.shape
        m = torch.zeros(b * h * w, dtype=torch.bool, device=self.view.device)
        m[self.view * (h * w) + self.pixel] = True
        return m.view(b, h, w)


def _corner_rows(values: torch.Tensor, triangles: torch.Tensor) -> torch.Tensor:
    """(B, N, C) per-vertex values -> (B * F, 3 * C) per-triangle corner rows. index_select
    (whose backward is index_add) rather than advanced indexing: the latter's backward is an
    accumulating index_put, several times slower on CPU."""
    b, _, c = values.shape
    return values.index_select(1, triangles.reshape(-1)).reshape(b * len(triangles), 3 * c)


def pixel_rays(intrinsics: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(B * H * W, 3) rays ((x - cx) / fx, (y - cy) / fy, 1) through every pixel centre of B
    views, row-major per view (the index ``fragments`` uses); reusable while intrinsics stay."""
    k = intrinsics
    y, x = torch.meshgrid(torch.arange(height, dtype=k.dtype, device=k.device),
                          torch.arange(width, dtype=k.dtype, device=k.device), indexing="ij")
    rx = (x[None] - k[:, 2, None, None]) / k[:, 0, None, None]
    ry = (y[None] - k[:, 3, None, None]) / k[:, 1, None, None]
    return torch.stack([rx, ry, torch.ones_like(rx)], dim=-1).reshape(-1, 3)


def fragments(vertices: torch.Tensor, triangles: torch.Tensor, intrinsics: torch.Tensor,
              triangle_id: np.ndarray | torch.Tensor, pixel_mask: np.ndarray | torch.Tensor | None = None,
              rays: torch.Tensor | None = None) -> Fragments:
    """Differentiable barycentrics and depth of the covered pixels.

    vertices: (B, N, 3) camera frame (requires grad as needed); triangles: (F, 3) long;
    intrinsics: (B, 4) fx, fy, cx, cy; triangle_id: (B, H, W) from ``rasterize``;
    pixel_mask: optional (B, H, W) bool, the only pixels wanted (e.g. those a loss uses);
    rays: optional ``pixel_rays(intrinsics, H, W)``, to reuse.

    With the triangle's camera-space corners a, b, c as the columns of M, the point z r on
    the pixel ray r has barycentrics l = z M^-1 r, and sum(l) = 1 gives z. Rows of M^-1 are
    (b x c, c x a, a x b) / det M, so per triangle three cross products and per pixel one
    3x3 product: w = adj(M) r, l = w / sum(w), z = det M / sum(w). Perspective-correct by
    construction; the triangle tables are per view and triangle (B * F), far fewer than the
    pixels.
    """
    dev, dt = vertices.device, vertices.dtype
    tid = torch.as_tensor(triangle_id, device=dev).long()
    b, h, w = tid.shape
    flat = tid.view(b, -1)
    keep = flat >= 0
    if pixel_mask is not None:
        keep &= torch.as_tensor(pixel_mask, device=dev).view(b, -1)
    view, pixel = torch.nonzero(keep, as_tuple=True)
    tri = flat[view, pixel]
    if rays is None:
        rays = pixel_rays(intrinsics.to(dev, dt), h, w)
    ray = rays.index_select(0, view * (h * w) + pixel)                  # (M, 3)
    rows = view * len(triangles) + tri
    A, Bv, Cv = (vertices.index_select(1, triangles[:, k]) for k in range(3))   # (B, F, 3) each
    bc = torch.cross(Bv, Cv, dim=-1)
    adj = torch.stack([bc, torch.cross(Cv, A, dim=-1), torch.cross(A, Bv, dim=-1)], dim=2)  # (B, F, 3, 3)
    det = (A * bc).sum(-1)                                               # (B, F)
    adj_p = adj.reshape(-1, 9).index_select(0, rows).view(-1, 3, 3)     # (M, 3, 3)
    # adj r with r_z = 1, as two fused multiply-adds (a (M, 3, 3) product + sum costs 3x)
    wts = torch.addcmul(torch.addcmul(adj_p[:, :, 2], adj_p[:, :, 0], ray[:, 0:1]), adj_p[:, :, 1], ray[:, 1:2])
    tot = wts.sum(-1)
    tot = torch.where(tot.abs() < 1e-30, torch.full_like(tot, 1e-30), tot)   # grazing: finite
    inv = 1.0 / tot
    bary = wts * inv[:, None]
    z = det.reshape(-1).index_select(0, rows) * inv
    return Fragments(view, pixel, tri, bary, z, (b, h, w), rows)


def interpolate_vertex(values: torch.Tensor, triangles: torch.Tensor, frags: Fragments) -> torch.Tensor:
    """Per-vertex values (B, N, C) or (N, C) -> per-fragment (M, C)."""
    if values.dim() == 2:
        values = values[None].expand(frags.shape[0], -1, -1)
    c = values.shape[-1]
    vals = _corner_rows(values, triangles).index_select(0, frags.rows).view(-1, 3, c)
    return _blend(frags.bary, vals)


def _blend(bary: torch.Tensor, vals: torch.Tensor) -> torch.Tensor:
    """sum_k bary[:, k] vals[:, k]: (M, 3), (M, 3, C) -> (M, C), as fused multiply-adds."""
    b = bary[..., None]
    return torch.addcmul(torch.addcmul(vals[:, 0] * b[:, 0], vals[:, 1], b[:, 1]), vals[:, 2], b[:, 2])


def interpolate_corner(values: torch.Tensor, frags: Fragments) -> torch.Tensor:
    """Per-triangle-corner values (F, 3, C) -> per-fragment (M, C) (UVs across seams)."""
    return _blend(frags.bary, values.index_select(0, frags.triangle))


def vertex_normals(vertices: torch.Tensor, triangles: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals (B, N, 3) of (B, N, 3) vertices; triangles (F, 3) long.
    Vertices used by no triangle get an arbitrary unit vector."""
    v0, v1, v2 = (vertices[:, triangles[:, k]] for k in range(3))
    fn = torch.cross(v1 - v0, v2 - v0, dim=-1)                           # (B, F, 3), |.| = 2 area
    fn = torch.nan_to_num(fn, nan=0.0, posinf=0.0, neginf=0.0)          # a broken vertex spoils only itself
    n = torch.zeros_like(vertices)
    for k in range(3):
        n = n.index_add(1, triangles[:, k], fn)
    return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-20)


def sample_texture(texture: torch.Tensor, uv: torch.Tensor, tile: int = 0) -> torch.Tensor:
    """Bilinear lookup of a (C, R, R) map at (M, 2) UVs -> (M, C) (border-clamped).

    Texel convention of ``render.uv``: column = (u - tile) R - 0.5, row = (1 - v) R - 0.5,
    which is grid_sample's align_corners=False mapping of x = 2 (u - tile) - 1, y = 1 - 2 v.
    """
    grid = torch.stack([2.0 * (uv[:, 0] - tile) - 1.0, 1.0 - 2.0 * uv[:, 1]], dim=-1)
    out = torch.nn.functional.grid_sample(texture[None], grid[None, :, None].to(texture.dtype),
                                          mode="bilinear", padding_mode="border", align_corners=False)
    return out[0, :, :, 0].T


# --- spherical-harmonics shading -------------------------------------------------------------

# 2nd-order SH irradiance with the constants of render/sh.py (sh.sh_basis is the numpy twin)

def sh_basis(normals: torch.Tensor) -> torch.Tensor:
    """(..., 3) unit normals -> (..., 9) irradiance basis (H_0 = 1)."""
    x, y, z = normals.unbind(-1)
    one = torch.ones_like(x)
    return torch.stack([_C0 * one, _C1 * y, _C1 * z, _C1 * x, _C2 * x * y, _C2 * y * z,
                        _C3 * (3.0 * z * z - 1.0), _C2 * x * z, _C4 * (x * x - y * y)], dim=-1)


def ambient_sh(n_views: int, level: float = 1.0, dtype=torch.float32, device=None) -> torch.Tensor:
    """(B, 9, 3) SH coefficients of uniform light ``level`` (the usual initialisation)."""
    sh = torch.zeros(n_views, 9, 3, dtype=dtype, device=device)
    sh[:, 0] = level
    return sh


def shade(albedo: torch.Tensor, normals: torch.Tensor, sh: torch.Tensor, view: torch.Tensor) -> torch.Tensor:
    """Lambertian SH shading: albedo (M, 3) x irradiance of unit normals (M, 3) under per-view
    coefficients sh (B, 9, 3) (27 per view) -> (M, 3) linear RGB."""
    basis = sh_basis(normals / normals.norm(dim=-1, keepdim=True).clamp_min(1e-20))  # (M, 9)
    if len(view) and bool((view[1:] >= view[:-1]).all()):
        # fragments come sorted by view: one (m, 9) @ (9, 3) product per view, no (M, 9, 3) gather
        counts = torch.bincount(view, minlength=sh.shape[0]).tolist()
        irr = torch.cat([blk @ sh[b] for b, blk in enumerate(torch.split(basis, counts)) if len(blk)])
    else:
        irr = (basis[..., None] * sh[view]).sum(1)                                    # (M, 3)
    return albedo * irr


# --- one call --------------------------------------------------------------------------------

@dataclass
class Render:
    """Rendered views: rgb (B, H, W, 3) linear, depth (B, H, W) metres (0 off the mesh),
    mask (B, H, W) bool, plus the fragments for per-pixel losses."""

    rgb: torch.Tensor
    depth: torch.Tensor
    mask: torch.Tensor
    frags: Fragments


def render(vertices: torch.Tensor, triangles: torch.Tensor, intrinsics: torch.Tensor, height: int, width: int,
           texture: torch.Tensor | None = None, triangle_uv: torch.Tensor | None = None,
           sh: torch.Tensor | None = None, triangle_id: np.ndarray | None = None) -> Render:
    """Render B views of one mesh given per view in camera coordinates.

    vertices: (B, N, 3); triangles: (F, 3) long (the triangles to draw); intrinsics (B, 4);
    texture: (3, R, R) linear albedo of UV tile 0 with triangle_uv (F, 3, 2) corner UVs, or
    None (white); sh: (B, 9, 3) or None (ambient 1); triangle_id: a precomputed visibility
    (B, H, W) to reuse, else rasterised here.
    """
    if triangle_id is None:
        triangle_id = rasterize(vertices, triangles.cpu().numpy(), intrinsics, height, width)
    frags = fragments(vertices, triangles, intrinsics, triangle_id)
    normals = interpolate_vertex(vertex_normals(vertices, triangles), triangles, frags)
    if texture is not None and triangle_uv is not None:
        alb = sample_texture(texture, interpolate_corner(triangle_uv, frags))
    else:
        alb = torch.ones(len(frags.view), 3, dtype=vertices.dtype, device=vertices.device)
    if sh is None:
        sh = ambient_sh(vertices.shape[0], dtype=vertices.dtype, device=vertices.device)
    rgb = frags.scatter(shade(alb, normals, sh, frags.view))
    depth = frags.scatter(frags.depth[:, None])[..., 0]
    return Render(rgb, depth, frags.mask(), frags)
