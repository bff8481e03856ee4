"""Renderable heads for the simulator: geometry, materials, and what scoring needs.

A ``SimHead`` is plain arrays: a triangle mesh in head-model coordinates (metres, x to the
subject's left, y up, z out of the face), per-triangle materials (a UV texture or per-vertex
colours), optional expression offsets, the 68 landmarks and the face region for scoring.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import artefacts
from ..errors import InputError
from ..model.obj import UNITS, detect_units, read_obj, triangulate
from ..model.package import MorphableModel
from ..color import srgb_decode

# ICT parts a game engine draws as transparent overlays or alpha-tested strips (the lashes):
# drawn opaque they would put dark shells around the eyes, so they are left out.
_OVERLAY_PARTS = ("eye_occlusion_left", "eye_occlusion_right", "eye_blend_left", "eye_blend_right",
                  "lacrimal_left", "lacrimal_right", "eyelashes_left", "eyelashes_right")


@dataclass
class SimHead:
    """vertices (N, 3) m; triangles (F, 3); corner_uv (F, 3, 2); triangle_texture (F,) index into
    ``textures`` ((H, W, 3) float32 linear RGB) or -1 for per-vertex ``vertex_colors`` (N, 3)."""

    vertices: np.ndarray
    triangles: np.ndarray
    corner_uv: np.ndarray
    triangle_texture: np.ndarray
    textures: list[np.ndarray]
    vertex_colors: np.ndarray
    landmarks68: np.ndarray | None
    face_vertices: np.ndarray
    kind: str
    source: str
    topology: str
    expressions: np.ndarray | None = None      # (E, N, 3) offsets
    expression_names: list[str] = field(default_factory=list)
    albedo_path: Path | None = None
    eye_triangles: np.ndarray | None = None    # (F,) bool: the eyeballs, to tell closed eyes
    hair: Any = None                           # synth.scalp_hair.SimHair: scalp hair, rigid on the skull
    hair_style: str | None = None              # the hair truth's label (also "bald", without hair)

    def shape(self, weights: dict[str, float]) -> np.ndarray:
        """Vertices (N, 3) with expression weights applied (names without the _L/_R suffix
        drive both sides: ``eyeBlink`` -> eyeBlink_L and eyeBlink_R)."""
        v = self.vertices.astype(np.float64).copy()
        if self.expressions is None:
            return v
        for name, w in weights.items():
            if w == 0:
                continue
            for k, e in enumerate(self.expression_names):
                if e == name or e in (f"{name}_L", f"{name}_R"):
                    v += w * self.expressions[k]
        return v

    @property
    def supports(self) -> set[str]:
        """Expression names (side-less too) this head can show."""
        names = set(self.expression_names)
        return names | {n[:-2] for n in names if n.endswith(("_L", "_R"))}


def head_from_model(model: MorphableModel, vertices: np.ndarray, albedo: np.ndarray,
                    part_colors: dict[str, tuple[float, float, float]], skin_rgb: tuple[float, float, float],
                    kind: str, source: str, albedo_path: Path | None = None,
                    vertex_colors: np.ndarray | None = None) -> SimHead:
    """A head in the model's topology. ``albedo``: (H, W, 3) linear face map for UV tile 0.

    Face-part triangles in tile 0 use the map; other skin (tile 1: back of head, neck) gets
    ``skin_rgb``; eyes, teeth and mouth parts get ``part_colors`` (linear RGB by part name) or
    the given per-vertex colours.
    """
    keep = ~np.isin(np.array(model.part_names)[model.triangle_part], _OVERLAY_PARTS)
    tris = model.triangles[keep]
    corner_uv = model.uv[model.triangle_uv[keep]]
    part = np.array(model.part_names)[model.triangle_part[keep]]
    textured = (part == "face") & (corner_uv[..., 0].max(axis=1) < 1.0)
    colors = np.tile(np.asarray(skin_rgb, np.float32), (model.n_vertices, 1))
    for name, rgb in part_colors.items():
        if name in model.vertex_sets:
            colors[model.vertex_sets[name]] = rgb
    if vertex_colors is not None:
        colors = np.asarray(vertex_colors, np.float32)
    return SimHead(
        vertices=np.asarray(vertices, np.float64), triangles=tris, corner_uv=corner_uv.astype(np.float32),
        triangle_texture=np.where(textured, 0, -1), textures=[np.asarray(albedo, np.float32)],
        vertex_colors=colors, landmarks68=np.asarray(vertices)[model.vertex_sets["landmarks68"]],
        face_vertices=np.array(model.vertex_sets["face_narrow"]), kind=kind, source=source,
        topology=model.manifest.get("name", "model"), expressions=np.asarray(model.expressions),
        expression_names=list(model.expression_names), albedo_path=albedo_path,
        eye_triangles=np.isin(part, ("eyeball_left", "eyeball_right")))


def head_from_subject(subject_dir: str | Path, model: MorphableModel) -> SimHead:
    """A population subject (``DATASET/subjects/NNNN``, see ``synth.population``) ready to render.

    The mesh's per-vertex colours colour everything outside the face UV tile (eyes, teeth,
    mouth, back of the head); the albedo map covers the face.
    """
    subject_dir = Path(subject_dir)
    mesh = artefacts.read_ply(subject_dir / "mesh.ply")
    if len(mesh["vertices"]) != model.n_vertices or "colors" not in mesh:
        raise InputError(subject_dir / "mesh.ply", f"expected {model.n_vertices} coloured vertices in the model's topology")
    albedo_path = subject_dir / "albedo.exr"
    albedo = artefacts.read_exr(albedo_path)
    colors = srgb_decode(mesh["colors"].astype(np.float32) / 255.0).astype(np.float32)
    return head_from_model(model, mesh["vertices"].astype(np.float64), albedo[..., :3], {}, (0.0, 0.0, 0.0),
                           "population", str(subject_dir), albedo_path=albedo_path, vertex_colors=colors)


def _mtl_texture(obj_path: Path, data: bytes) -> Path | None:
    """The map_Kd image named by an OBJ's mtllib, if any."""
    for line in data.split(b"\n"):
        if line.startswith(b"mtllib "):
            mtl = obj_path.parent / line.split(maxsplit=1)[1].strip().decode()
            if mtl.is_file():
                for ml in mtl.read_bytes().split(b"\n"):
                    if ml.strip().startswith(b"map_Kd "):
                        return obj_path.parent / ml.split(maxsplit=1)[1].strip().decode()
    return None


def load_obj_part(path: Path, scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Vertices (N, 3) m, triangles (F, 3), corner UVs (F, 3, 2) and the linear texture of an OBJ."""
    try:
        data = path.read_bytes()
        obj = read_obj(data)
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except (ValueError, IndexError) as e:
        raise InputError(path, f"cannot parse OBJ ({e})") from None
    if len(obj.faces) == 0:
        raise InputError(path, "OBJ has no faces")
    tris, _ = triangulate(obj.faces)
    tri_uv, _ = triangulate(obj.face_uv)
    if len(obj.uv) == 0 or (tri_uv < 0).any():
        raise InputError(path, "OBJ has no UV coordinates for every face corner")
    tex_path = _mtl_texture(path, data)
    texture = None
    if tex_path is not None:
        texture = srgb_decode(artefacts.read_image(tex_path)[..., :3].astype(np.float32) / 255.0).astype(np.float32)
    return obj.vertices * scale, tris, obj.uv[tri_uv].astype(np.float32), texture


def head_from_external(head_obj: Path, extra_objs: list[Path], units: str | None, model: MorphableModel) -> SimHead:
    """An external textured head with the 68 landmarks and the face region put on it by
    registering the model's face onto it (``register.nicp.landmarks_on_external_head``)."""
    from ..register.nicp import landmarks_on_external_head

    if not head_obj.is_file():
        raise InputError(head_obj, "file not found")
    units = units or detect_units(read_obj(head_obj.read_bytes()).vertices, head_obj)
    transfer = landmarks_on_external_head(head_obj, model, scale_to_m=UNITS[units])
    return head_from_obj(head_obj, extra_objs, units, transfer.landmarks, transfer.face_vertices)


def head_from_obj(head_obj: Path, extra_objs: list[Path], units: str | None,
                  landmarks68: np.ndarray | None, face_vertices: np.ndarray | None) -> SimHead:
    """An external textured head (OBJ + MTL texture, e.g. ``ffhq-uv-head-1``) plus extra parts
    (eyeballs) in the same units. It must be upright and face +z (y up), as scans usually are.

    landmarks68: (68, 3) in the head's own coordinates scaled to metres, when known.
    face_vertices: indices of the face region for scoring; default: all head vertices in front
    of the ears (z above the mesh's middle).
    """
    if not head_obj.is_file():
        raise InputError(head_obj, "file not found")
    units = units or detect_units(read_obj(head_obj.read_bytes()).vertices, head_obj)
    scale = UNITS[units]
    verts, tris, uvs, texs, tex_index = [], [], [], [], []
    offset = 0
    for path in [head_obj, *extra_objs]:
        v, t, uv, tex = load_obj_part(path, scale)
        verts.append(v)
        tris.append(t + offset)
        uvs.append(uv)
        if tex is None:
            raise InputError(path, "no texture: its MTL file names no map_Kd image")
        texs.append(tex)
        tex_index.append(np.full(len(t), len(texs) - 1))
        offset += len(v)
    vertices = np.concatenate(verts)
    n_head = len(verts[0])
    if face_vertices is None:
        z = verts[0][:, 2]
        face_vertices = np.flatnonzero(z > 0.5 * (z.min() + z.max()))
    return SimHead(vertices=vertices, triangles=np.concatenate(tris), corner_uv=np.concatenate(uvs),
                   triangle_texture=np.concatenate(tex_index), textures=texs,
                   vertex_colors=np.zeros((len(vertices), 3), np.float32),
                   landmarks68=landmarks68, face_vertices=np.asarray(face_vertices)[np.asarray(face_vertices) < n_head],
                   kind="external", source=str(head_obj), topology="external")


def beard_weights(vertices: np.ndarray, landmarks68: np.ndarray, face_vertices: np.ndarray,
                  soft_m: float = 0.006) -> np.ndarray:
    """(N,) beard coverage in [0, 1] of head vertices (model frame: y up, z out of the face):
    face vertices below the mouth corners and in front of the jaw corners, fading in over
    ``soft_m`` below the corners and towards the sides (landmarks68: (68,) vertex ids)."""
    V = np.asarray(vertices, np.float64)
    lm = V[np.asarray(landmarks68)]
    mouth_y = lm[[48, 54], 1].mean()
    half = 0.5 * abs(lm[12, 0] - lm[4, 0])               # half the jaw width at the mouth corners
    w = np.clip((mouth_y - V[:, 1]) / soft_m, 0, 1)
    w *= np.clip((half - np.abs(V[:, 0] - lm[8, 0])) / soft_m, 0, 1)
    w *= V[:, 2] > lm[[4, 12], 2].mean()
    out = np.zeros(len(V))
    out[face_vertices] = w[face_vertices]
    return out


def add_beard(vertices: np.ndarray, normals: np.ndarray, weights: np.ndarray, thickness_m: float) -> np.ndarray:
    """Vertices (N, 3) pushed out along their unit normals (N, 3) by ``thickness_m`` x weights (N,):
    the volume a beard puts in front of the chin (the depth sensor sees hair, not skin)."""
    return vertices + normals * (thickness_m * weights)[:, None]
