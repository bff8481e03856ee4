"""The neutral head as Wavefront OBJ + MTL, for tools without glTF.

One ``o`` group per engine mesh, ``usemtl`` per material; positions and normals per rig
vertex (shared across UV seams), texture coordinates per split vertex in OBJ's convention
(v up, each material's tile subtracted, so every map is an ordinary 0..1 image).
Morph targets are not part of OBJ; the GLB carries them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .meshes import Mesh
from .rig_folder import Hair, Material


def _lines(prefix: str, a: np.ndarray, fmt: str) -> str:
    if not len(a):
        return ""
    row = prefix + " " + " ".join([fmt] * a.shape[1]) + "\n"
    return (row * len(a)) % tuple(a.ravel().tolist())


def write_obj(obj_path: Path, mtl_name: str, vertices: np.ndarray, normals: np.ndarray, meshes: list[Mesh],
              material_names: list[str], hair: Hair | None = None) -> None:
    """Write ``obj_path`` for ``meshes`` (their primitives index ``vertices``/``normals`` (N, 3))."""
    parts = [f"# hifihead export: neutral head, metres, y up\nmtllib {mtl_name}\n",
             _lines("v", vertices, "%.6f"), _lines("vn", normals, "%.4f")]
    n_vt = 0
    faces = []
    for mesh in meshes:
        faces.append(f"o {mesh.name}\n")
        for p in mesh.primitives:
            parts.append(_lines("vt", np.stack([p.uv[:, 0], 1.0 - p.uv[:, 1]], axis=1), "%.6f"))
            v = p.vertex[p.triangles.astype(np.int64)] + 1
            vt = p.triangles.astype(np.int64) + n_vt + 1
            corner = np.stack([v, vt, v], axis=2).reshape(len(v), 9)
            faces.append(f"usemtl {material_names[p.material]}\n")
            faces.append(_faces(corner))
            n_vt += len(p.uv)
    if hair is not None:
        base = len(vertices)
        parts += [_lines("v", hair.vertices, "%.6f"), _lines("vn", hair.normals, "%.4f")]
        parts.append(_lines("vt", hair.uv, "%.6f"))
        t = hair.triangles.astype(np.int64)
        corner = np.stack([t + base + 1, t + n_vt + 1, t + base + 1], axis=2).reshape(len(t), 9)
        faces += ["o hair\n", "usemtl hair\n", _faces(corner)]
    obj_path.write_text("".join(parts + faces))


def _faces(corner: np.ndarray) -> str:
    """``f v/vt/vn v/vt/vn v/vt/vn`` lines of (m, 9) 1-based indices."""
    return ("f %d/%d/%d %d/%d/%d %d/%d/%d\n" * len(corner)) % tuple(corner.ravel().tolist())


def write_mtl(path: Path, materials: list[tuple[str, Material, str, str | None]]) -> None:
    """Materials as (name, material, albedo file, normal file or None), file names relative to the MTL."""
    out = ["# hifihead export\n"]
    for name, m, albedo, normal in materials:
        out.append(f"newmtl {name}\nKa 0 0 0\nKd 1 1 1\nKs 0.04 0.04 0.04\nNs 40\nillum 2\nmap_Kd {albedo}\n")
        if m.alpha != "OPAQUE":
            out.append(f"map_d {albedo}\n")
        if normal is not None:
            # Blender's and most importers' spelling for a tangent-space normal map
            out.append(f"norm {normal}\nmap_Bump -bm 1 {normal}\n")
        out.append("\n")
    path.write_text("".join(out))
