"""A small Wavefront OBJ reader for registered meshes (positions, UVs, mixed quads/triangles)."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError

_V = re.compile(rb"^v\s+(\S+)\s+(\S+)\s+(\S+)", re.M)
_VT = re.compile(rb"^vt\s+(\S+)\s+(\S+)", re.M)


@dataclass
class ObjMesh:
    """Polygons as stored: ``faces``/``face_uv`` are (F, 4) 0-based indices, -1 padding for triangles."""

    vertices: np.ndarray     # (N, 3) float64
    uv: np.ndarray           # (T, 2) float64
    faces: np.ndarray        # (F, 4) int64
    face_uv: np.ndarray      # (F, 4) int64
    face_material: np.ndarray  # (F,) int64 index into materials
    materials: list[str]


# Head sizes used to detect the units of an external mesh: the largest bounding-box extent of
# a head (with or without neck and shoulders) in metres.
HEAD_EXTENT_M = (0.12, 0.8)
UNITS = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001}


def detect_units(vertices: np.ndarray, source: Path) -> str:
    """Which of m/dm/cm/mm makes the mesh head-sized; InputError when none or several do."""
    extent = float(np.ptp(vertices, axis=0).max())
    fits = [u for u, s in UNITS.items() if HEAD_EXTENT_M[0] <= extent * s <= HEAD_EXTENT_M[1]]
    if len(fits) != 1:
        raise InputError(source, f"cannot tell the mesh's units from its size ({extent:g} units across); pass --units")
    return fits[0]


def read_positions(data: bytes) -> np.ndarray:
    """Only the ``v`` lines of an OBJ as (N, 3) float64: fast path for morph targets."""
    lines = [ln for ln in data.split(b"\n") if ln.startswith(b"v ")]
    return np.array(b" ".join(ln[2:] for ln in lines).split(), dtype=np.float64).reshape(-1, 3)


def read_obj(data: bytes) -> ObjMesh:
    """Parse an OBJ with ``v``, ``vt``, ``usemtl`` and ``f v/vt ...`` polygons of 3 or 4 corners."""
    vertices = np.array(_V.findall(data), dtype=np.float64).reshape(-1, 3)
    uv = np.array(_VT.findall(data), dtype=np.float64).reshape(-1, 2)
    faces, face_uv, face_mat, materials = [], [], [], []
    current = -1
    for line in data.split(b"\n"):
        if line.startswith(b"f "):
            corners = line.split()[1:]
            if not 3 <= len(corners) <= 4:
                raise ValueError(f"polygon with {len(corners)} corners; only triangles and quads are supported")
            idx = [c.split(b"/") for c in corners] + [[b"0", b"0"]] * (4 - len(corners))
            faces.append([int(c[0]) - 1 for c in idx])
            face_uv.append([int(c[1]) - 1 if len(c) > 1 and c[1] else -1 for c in idx])
            face_mat.append(current)
        elif line.startswith(b"usemtl "):
            materials.append(line.split(maxsplit=1)[1].strip().decode())
            current = len(materials) - 1
    return ObjMesh(vertices, uv, np.array(faces, np.int64), np.array(face_uv, np.int64),
                   np.array(face_mat, np.int64), materials)


def triangulate(quads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split (F, 4) polygons (-1 = triangle) into triangles, keeping the winding.

    A quad (a, b, c, d) becomes (a, b, c) and (a, c, d). Returns triangles (T, 3) and, for each
    triangle, the index of the polygon it came from (T,).
    """
    is_quad = quads[:, 3] >= 0
    first = quads[:, [0, 1, 2]]
    second = quads[is_quad][:, [0, 2, 3]]
    tris = np.concatenate([first, second])
    origin = np.concatenate([np.arange(len(quads)), np.flatnonzero(is_quad)])
    order = np.argsort(origin, kind="stable")  # keep the triangles of a polygon together
    return tris[order], origin[order]
