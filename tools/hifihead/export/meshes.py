"""The rig's head as engine meshes: named meshes of model parts, one primitive per material,
vertices split at UV seams, vertex normals, tangents, and which morph targets move what.

Per-corner UVs (the model's ``triangle_uv``) become one vertex per unique (vertex, UV) pair,
as glTF and engines need; every split vertex keeps the index of its rig vertex
(:attr:`Primitive.vertex`), so normals and morph offsets follow the split. UDIM tiles become
separate primitives whose texture coordinates are ``u - tile``, with glTF's v pointing down
(``v_gltf = 1 - v``, the texel convention of ``render/uv.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..geometry import vertex_normals
from .rig_folder import Material, Rig

# Engine meshes and the model parts in each (contract: head = skin; eyes, teeth, gums and
# tongue, lashes separate so a tool can hide or re-material them). A part not listed here
# becomes a mesh of its own name.
MESH_PARTS = {
    "head": ["face", "head_neck", "mouth_socket", "eye_socket_left", "eye_socket_right"],
    "eyeball_left": ["eyeball_left", "lacrimal_left", "eye_blend_left", "eye_occlusion_left"],
    "eyeball_right": ["eyeball_right", "lacrimal_right", "eye_blend_right", "eye_occlusion_right"],
    "teeth": ["teeth"],
    "gums_tongue": ["gums_tongue"],
    "eyelashes": ["eyelashes_left", "eyelashes_right"],
}
# Offsets at or below this length (metres) are not stored in a morph target: 0.01 mm is far
# below anything visible and keeps the targets sparse (ICT's shapes touch every vertex of
# their region with tiny values).
MORPH_EPS_M = 1e-5


@dataclass
class Primitive:
    """One material's triangles of a mesh, vertices split at UV seams."""

    material: int             # index into Rig.materials (or -1: the hair's own)
    vertex: np.ndarray        # (n,) int64: rig vertex of each split vertex
    positions: np.ndarray     # (n, 3) float32 neutral, metres
    normals: np.ndarray       # (n, 3) float32 unit
    uv: np.ndarray            # (n, 2) float32 glTF texture space (u - tile, 1 - v)
    tangents: np.ndarray | None  # (n, 4) float32 (xyz unit, w = +-1) when the material has a normal map
    triangles: np.ndarray     # (m, 3) uint32 into the split vertices


@dataclass
class Mesh:
    name: str
    primitives: list[Primitive]


def triangle_materials(rig: Rig) -> np.ndarray:
    """Material index (F,) of every model triangle, -1 for parts no material lists.

    A triangle of part p in UDIM tile t takes the material listing p with tile t, else the
    only material of tile t (e.g. the face triangles ICT puts in the scalp tile)."""
    model = rig.model
    tile = np.floor(model.uv[model.triangle_uv, 0].mean(axis=1)).astype(np.int64)
    part = np.asarray(model.triangle_part, np.int64)
    listed = {p for m in rig.materials for p in m.parts}
    out = np.full(len(tile), -1, np.int64)
    for p_index, p_name in enumerate(model.part_names):
        if p_name not in listed:
            continue
        sel = part == p_index
        for t in np.unique(tile[sel]):
            exact = [i for i, m in enumerate(rig.materials) if p_name in m.parts and m.tile == t]
            of_tile = [i for i, m in enumerate(rig.materials) if m.tile == t]
            choice = exact or (of_tile if len(of_tile) == 1 else [])
            if not choice:
                raise InputError(rig.textures / "textures.json", f"no material for part {p_name!r} in UV tile {t}")
            out[sel & (tile == t)] = choice[0]
    return out


def tangents(positions: np.ndarray, normals: np.ndarray, uv_gltf: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Per-vertex tangents (n, 4), MikkTSpace conventions: xyz along +u, orthogonal to the
    normal, unit; w = +-1 so that cross(normal, xyz) * w points along +v of the texture as
    stored in the model (up in the image, the normal map's +Y, glTF's convention).

    Per-triangle dP/du and dP/dv, normalised, area-weighted onto the corners (MikkTSpace
    weights by corner angle; the two agree on a regular mesh); triangles with degenerate UVs
    give nothing, and a vertex left without a tangent gets any unit vector orthogonal to
    its normal."""
    p = positions.astype(np.float64)
    uv = np.stack([uv_gltf[:, 0], 1.0 - uv_gltf[:, 1]], axis=1).astype(np.float64)  # v up
    t = triangles.astype(np.int64)
    e1, e2 = p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]]
    d1, d2 = uv[t[:, 1]] - uv[t[:, 0]], uv[t[:, 2]] - uv[t[:, 0]]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    ok = np.abs(det) > 1e-20
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)[:, None]
    du = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) * inv
    dv = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) * inv
    area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)[:, None]
    du = du / np.maximum(np.linalg.norm(du, axis=1, keepdims=True), 1e-30) * area
    dv = dv / np.maximum(np.linalg.norm(dv, axis=1, keepdims=True), 1e-30) * area
    n_v = len(p)
    acc_u = np.stack([np.bincount(t.ravel(), np.repeat(du[:, k], 3), n_v) for k in range(3)], axis=1)
    acc_v = np.stack([np.bincount(t.ravel(), np.repeat(dv[:, k], 3), n_v) for k in range(3)], axis=1)
    n = normals.astype(np.float64)
    tan = acc_u - n * np.sum(acc_u * n, axis=1, keepdims=True)
    length = np.linalg.norm(tan, axis=1, keepdims=True)
    # fallback for vertices without a usable tangent: the axis least aligned with n, made orthogonal
    axis = np.eye(3)[np.argmin(np.abs(n), axis=1)]
    fallback = axis - n * np.sum(axis * n, axis=1, keepdims=True)
    tan = np.where(length > 1e-12, tan, fallback)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    w = np.where(np.sum(np.cross(n, tan) * acc_v, axis=1) < 0, -1.0, 1.0)
    return np.concatenate([tan, w[:, None]], axis=1).astype(np.float32)


def split_primitive(material: int, vertices: np.ndarray, normals: np.ndarray, triangles: np.ndarray,
                    triangle_uv: np.ndarray, uv: np.ndarray, tile: int, with_tangents: bool) -> Primitive:
    """The primitive of ``triangles`` (m, 3) with per-corner UV indices ``triangle_uv`` (m, 3)
    into ``uv`` (T, 2) (UDIM, v up): one split vertex per unique (vertex, uv index)."""
    key = triangles.astype(np.int64).ravel() * len(uv) + triangle_uv.astype(np.int64).ravel()
    unique, inverse = np.unique(key, return_inverse=True)
    vertex, uv_index = unique // len(uv), unique % len(uv)
    st = np.stack([uv[uv_index, 0] - tile, 1.0 - uv[uv_index, 1]], axis=1).astype(np.float32)
    pos = vertices[vertex].astype(np.float32)
    nrm = normals[vertex].astype(np.float32)
    tri = inverse.reshape(-1, 3).astype(np.uint32)
    tan = tangents(pos, nrm, st, tri) if with_tangents else None
    return Primitive(material, vertex, pos, nrm, st, tan, tri)


def unit_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (N, 3); vertices without area get +z (glTF needs unit normals)."""
    n = vertex_normals(vertices, triangles)
    bad = np.linalg.norm(n, axis=1) < 0.5
    n[bad] = (0.0, 0.0, 1.0)
    return n


def build_meshes(rig: Rig) -> list[Mesh]:
    """The rig's engine meshes (MESH_PARTS order), without morph targets (see :func:`moving`)."""
    model = rig.model
    mat = triangle_materials(rig)
    used = mat >= 0
    normals = unit_normals(rig.neutral, model.triangles[used])
    part_of = {p: name for name, parts in MESH_PARTS.items() for p in parts}
    order = list(MESH_PARTS) + [p for p in model.part_names if p not in part_of]
    tri_mesh = np.array([order.index(part_of.get(p, p)) for p in model.part_names])[model.triangle_part]
    meshes = []
    for m_index, name in enumerate(order):
        prims = []
        for k in np.unique(mat[(tri_mesh == m_index) & used]):
            sel = (tri_mesh == m_index) & (mat == k)
            material: Material = rig.materials[k]
            prims.append(split_primitive(int(k), rig.neutral, normals, model.triangles[sel],
                                         model.triangle_uv[sel], model.uv, material.tile,
                                         material.normal is not None))
        if prims:
            meshes.append(Mesh(name, prims))
    return meshes


def moving(targets: np.ndarray, eps: float = MORPH_EPS_M) -> np.ndarray:
    """(K, N) bool: which rig vertices each target moves by more than ``eps`` metres."""
    return np.einsum("knc,knc->kn", targets, targets) > eps * eps
