"""The face UV tile as a place to paint on: per-texel anatomy of the model's mean head.

Built once per (model, resolution) and shared by all subjects: every head of a population has
the model's topology and UVs, so a texel means the same skin point on every head. Maps follow
``render.uv``'s texel convention (row 0 = v 1, the top of the face tile).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model.package import MorphableModel
from ..render.uv import bake_triangle_attribute, bake_vertex_attribute, nearest_inside, uv_rasterize, uv_to_pixel

FACE_TILE = 0


@dataclass
class FaceUV:
    """Per-texel geometry of UV tile 0 for the face part (all maps (R, R, ...) float32).

    triangle_id: (R, R) int32 index into model.triangles, -1 off the charts.
    inside: (R, R) bool, texels covered by a face triangle.
    fill_rows, fill_cols: (R, R) nearest inside texel, to pad maps beyond the charts.
    position: (R, R, 3) mean-shape position, millimetres, model coordinates (padded outside).
    mm_per_px: (R, R) texel size (square root of the skin area one texel covers), mm.
    area_mm2: (R, R) skin area of a texel, mm^2.
    gradient_to_tangent: (R, R, 2, 2) maps an image gradient (d/dcol, d/drow) of a height in
        mm to its surface gradient's (tangent, bitangent) components: the linear part of the
        tangent-space normal (see ``skin.normal_map``).
    border_mm: (R, R) distance to the outer border of the face chart (holes excluded), mm
        (texels times the median texel size).
    vertex_px: (N, 2) pixel (x, y) of every vertex in the face tile, NaN elsewhere.
    landmarks_px: (68, 2) pixel (x, y) of the Multi-PIE landmarks.
    landmarks_mm: (68, 3) mean-shape landmark positions, mm.
    regions: name -> (R, R) baked package region weight (nose, mouth, eye_left, eye_right).
    """

    resolution: int
    triangle_id: np.ndarray
    inside: np.ndarray
    fill_rows: np.ndarray
    fill_cols: np.ndarray
    position: np.ndarray
    mm_per_px: np.ndarray
    area_mm2: np.ndarray
    gradient_to_tangent: np.ndarray
    border_mm: np.ndarray
    vertex_px: np.ndarray
    landmarks_px: np.ndarray
    landmarks_mm: np.ndarray
    regions: dict[str, np.ndarray]

    @property
    def px_per_mm(self) -> float:
        """Typical texels per millimetre over the face (median)."""
        return float(1.0 / np.median(self.mm_per_px[self.inside]))

    def window(self, centre_mm: np.ndarray, radius_mm: float) -> tuple[slice, slice]:
        """Bounding box (rows, cols) of the chart texels within ``radius_mm`` (3D) of a point,
        to evaluate a local feature on a crop instead of the whole map."""
        step = max(1, self.resolution // 256)
        p = self.position[::step, ::step]
        near = (((p - np.asarray(centre_mm, np.float32)) ** 2).sum(axis=-1) < radius_mm ** 2) & self.inside[::step, ::step]
        if not near.any():
            return slice(0, 0), slice(0, 0)
        rows, cols = np.nonzero(near)
        r0, r1 = max(0, (rows.min() - 1) * step), min(self.resolution, (rows.max() + 2) * step)
        c0, c1 = max(0, (cols.min() - 1) * step), min(self.resolution, (cols.max() + 2) * step)
        return slice(r0, r1), slice(c0, c1)

    def pad(self, img: np.ndarray) -> np.ndarray:
        """Copy of a map with every texel off the charts set to its nearest chart texel."""
        return img[self.fill_rows, self.fill_cols]


def face_triangles(model: MorphableModel) -> np.ndarray:
    """Indices (F',) of the face-part triangles whose UVs lie in tile 0 (the face map)."""
    assert FACE_TILE == 0
    return model.face_triangles()


def vertex_uv(model: MorphableModel, triangles: np.ndarray) -> np.ndarray:
    """(N, 2) UV of each vertex as a corner of the given triangles, NaN for others (a vertex on
    a UV seam gets one of its corners)."""
    out = np.full((model.n_vertices, 2), np.nan)
    out[model.triangles[triangles].ravel()] = model.uv[model.triangle_uv[triangles].ravel()]
    return out


def _triangle_frames(model: MorphableModel, tris: np.ndarray, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Per triangle: (gradient_to_tangent (F', 2, 2), skin area of one texel in mm^2 (F',))."""
    p = model.mean.astype(np.float64)[model.triangles[tris]] * 1e3               # (F', 3, 3) mm
    t = model.uv.astype(np.float64)[model.triangle_uv[tris]]                       # (F', 3, 2)
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    d1, d2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    det = np.where(np.abs(det) < 1e-12, 1e-12, det)
    p_u = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) / det[:, None]                     # dP/du, mm per unit u
    p_v = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) / det[:, None]                     # dP/dv
    n = np.cross(e1, e2)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    tangent = p_u - (p_u * n).sum(1, keepdims=True) * n
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    bitangent = np.cross(n, tangent)
    # a mirrored UV chart flips the bitangent, as MikkTSpace's sign does
    bitangent *= np.where((bitangent * p_v).sum(1) < 0, -1.0, 1.0)[:, None]
    # image axes: d/dcol = dP/du / R, d/drow = -dP/dv / R
    jac = np.stack([p_u / resolution, -p_v / resolution], axis=-1)              # (F', 3, 2)
    metric = np.einsum("fci,fcj->fij", jac, jac)                                  # (F', 2, 2)
    surface_grad = jac @ np.linalg.inv(metric)                                    # grad h = J G^-1 dh
    frame = np.stack([tangent, bitangent], axis=1)                                # (F', 2, 3)
    to_tangent = frame @ surface_grad                                             # (F', 2, 2)
    area = np.abs(np.linalg.norm(np.cross(jac[..., 0], jac[..., 1]), axis=1))
    return to_tangent, area


def build_face_uv(model: MorphableModel, resolution: int) -> FaceUV:
    """Rasterise and bake the face tile at ``resolution`` (about 3 s at 2048)."""
    from scipy import ndimage     # here: the stages that use face_triangles alone need no scipy

    tris = face_triangles(model)
    local_id, bary = uv_rasterize(model.uv, model.triangle_uv[tris], resolution, FACE_TILE)
    inside = local_id >= 0
    rows, cols = nearest_inside(inside)
    pad = lambda img: img[rows, cols]                                            # noqa: E731

    position = pad(bake_vertex_attribute(model.mean * 1e3, model.triangles[tris], local_id, bary))
    to_tangent, area = _triangle_frames(model, tris, resolution)
    grad = pad(bake_triangle_attribute(to_tangent.reshape(-1, 4), local_id).reshape(resolution, resolution, 2, 2))
    area_map = pad(bake_triangle_attribute(area, local_id))
    regions = {k: bake_vertex_attribute(model.regions[k], model.triangles[tris], local_id, bary)
               for k in ("nose", "mouth", "eye_left", "eye_right")}

    mm_per_px = np.sqrt(area_map)
    solid = ndimage.binary_fill_holes(inside)
    border = ndimage.distance_transform_edt(solid).astype(np.float32) * np.float32(np.median(mm_per_px[inside]))

    v_px = uv_to_pixel(vertex_uv(model, tris), resolution, FACE_TILE)
    lm = np.asarray(model.vertex_sets["landmarks68"])
    return FaceUV(
        resolution=resolution,
        triangle_id=np.where(inside, tris[np.maximum(local_id, 0)], -1).astype(np.int32),
        inside=inside, fill_rows=rows, fill_cols=cols,
        position=position.astype(np.float32), mm_per_px=mm_per_px.astype(np.float32),
        area_mm2=area_map.astype(np.float32), gradient_to_tangent=grad.astype(np.float32),
        border_mm=border, vertex_px=v_px, landmarks_px=v_px[lm],
        landmarks_mm=model.mean[lm].astype(np.float64) * 1e3, regions=regions)
