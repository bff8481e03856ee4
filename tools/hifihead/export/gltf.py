"""The head as one glTF 2.0 binary: meshes, PBR materials with embedded PNG maps, morph targets.

Morph targets: every mesh that any target moves carries all K targets (same order, names in
``mesh.extras.targetNames``); per primitive and target, the offsets are stored sparse
(indices + values of the vertices that move) when that is smaller than dense, as a dense
float32 accessor otherwise (a target that does not touch the primitive: sparse with one
explicit zero). Meshes no target moves (the hair) have none.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .glb import ELEMENT_ARRAY_BUFFER, TRIANGLES, GlbBuilder
from .meshes import Mesh, Primitive, moving
from .rig_folder import Hair, Material, Rig

# Roughness by part (no roughness maps exist): wet eyes and enamel shine, skin does not.
_ROUGHNESS = {"eyeball_left": 0.1, "eyeball_right": 0.1, "teeth": 0.3, "gums_tongue": 0.35}
SKIN_ROUGHNESS = 0.55


@dataclass
class GlbStats:
    """What went into the file: per mesh vertices, triangles and stored morph offsets."""

    meshes: list[dict] = field(default_factory=list)
    bytes_total: int = 0
    bytes_images: int = 0


def _material(builder: GlbBuilder, m: Material, textures: dict[Path, int]) -> int:
    def texture(path: Path) -> int:
        if path not in textures:
            textures[path] = builder.image_png(path.read_bytes(), path.stem)
        return textures[path]

    rough = min([_ROUGHNESS.get(p, SKIN_ROUGHNESS) for p in m.parts] or [SKIN_ROUGHNESS])
    doc = {"name": m.name,
           "pbrMetallicRoughness": {"baseColorTexture": {"index": texture(m.albedo)},
                                    "metallicFactor": 0.0, "roughnessFactor": rough},
           "alphaMode": m.alpha}
    if m.normal is not None:
        doc["normalTexture"] = {"index": texture(m.normal)}
    if m.alpha == "MASK":
        doc["alphaCutoff"] = 0.5
    if m.alpha != "OPAQUE":
        doc["doubleSided"] = True      # cards (lashes, hair) are seen from both sides
    return builder.material(doc)


def _attributes(builder: GlbBuilder, p: Primitive) -> dict[str, int]:
    attrs = {"POSITION": builder.accessor(p.positions, bounds=True),
             "NORMAL": builder.accessor(p.normals),
             "TEXCOORD_0": builder.accessor(p.uv)}
    if p.tangents is not None:
        attrs["TANGENT"] = builder.accessor(p.tangents)
    return attrs


def _targets(builder: GlbBuilder, p: Primitive, targets: np.ndarray, moves: np.ndarray) -> tuple[list[dict], int]:
    """POSITION morph targets of one primitive; returns them and the offsets stored."""
    out, stored = [], 0
    n = len(p.vertex)
    for k in range(len(targets)):
        idx = np.flatnonzero(moves[k, p.vertex])
        delta = targets[k, p.vertex[idx]]
        if len(idx) * (12 + (2 if n <= 65535 else 4)) < 12 * n:
            acc = builder.sparse_vec3(n, idx, delta)
        else:
            dense = np.zeros((n, 3), np.float32)
            dense[idx] = delta
            acc = builder.accessor(dense, bounds=True)
        stored += len(idx)
        out.append({"POSITION": acc})
    return out, stored


def build_glb(rig: Rig, meshes: list[Mesh], hair: Hair | None = None) -> tuple[bytes, GlbStats]:
    """The GLB of the rig's meshes (and the hair): bytes and what they hold."""
    builder = GlbBuilder()
    textures: dict[Path, int] = {}
    materials = {i: _material(builder, m, textures) for i, m in enumerate(rig.materials)
                 if any(p.material == i for mesh in meshes for p in mesh.primitives)}
    moves = moving(rig.targets)
    stats = GlbStats()
    for mesh in meshes:
        verts = np.concatenate([p.vertex for p in mesh.primitives])
        animated = bool(moves[:, verts].any())
        prims, stored = [], 0
        for p in mesh.primitives:
            prim = {"attributes": _attributes(builder, p), "mode": TRIANGLES, "material": materials[p.material],
                    "indices": builder.accessor(_indices(p.triangles), ELEMENT_ARRAY_BUFFER)}
            if animated:
                prim["targets"], s = _targets(builder, p, rig.targets, moves)
                stored += s
            prims.append(prim)
        builder.mesh(mesh.name, prims, rig.target_names if animated else None)
        stats.meshes.append({"name": mesh.name, "vertices": int(sum(len(p.vertex) for p in mesh.primitives)),
                             "triangles": int(sum(len(p.triangles) for p in mesh.primitives)),
                             "primitives": len(mesh.primitives), "morph_targets": len(rig.target_names) if animated else 0,
                             "morph_offsets_stored": int(stored)})
    if hair is not None:
        material = _material(builder, Material("hair", ["hair"], 0, hair.albedo, None, "MASK"), textures)
        st = np.stack([hair.uv[:, 0], 1.0 - hair.uv[:, 1]], axis=1).astype(np.float32)
        attrs = {"POSITION": builder.accessor(hair.vertices, bounds=True), "NORMAL": builder.accessor(hair.normals),
                 "TEXCOORD_0": builder.accessor(st)}
        builder.mesh("hair", [{"attributes": attrs, "mode": TRIANGLES, "material": material,
                               "indices": builder.accessor(_indices(hair.triangles), ELEMENT_ARRAY_BUFFER)}])
        stats.meshes.append({"name": "hair", "vertices": len(hair.vertices), "triangles": len(hair.triangles),
                             "primitives": 1, "morph_targets": 0, "morph_offsets_stored": 0})
    data = builder.to_bytes()
    stats.bytes_total = len(data)
    stats.bytes_images = sum(builder.doc["bufferViews"][im["bufferView"]]["byteLength"]
                             for im in builder.doc.get("images", []))
    return data, stats


def _indices(triangles: np.ndarray) -> np.ndarray:
    """Flat triangle indices, uint16 when the vertices allow (half the size)."""
    flat = np.asarray(triangles).ravel()
    return flat.astype(np.uint16 if flat.size and flat.max() < 65535 else np.uint32)
