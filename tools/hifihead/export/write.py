"""Write an export folder: GLB, OBJ/MTL with PNG maps, head.json and the viewer, atomically."""

from __future__ import annotations

import os
import re
import shutil
import time
from pathlib import Path

from .. import artefacts
from . import web
from .gltf import build_glb
from .meshes import MORPH_EPS_M, build_meshes, unit_normals
from .obj import write_mtl, write_obj
from .rig_folder import Hair, Material, Rig, load_hair, load_rig

FORMAT = "hifihead.export/1"
CAMERA_CONVENTION = ("OpenCV camera axes (x right, y down, z forward), metres; 4x4 row-major, "
                     "x_camera = T @ [x_model, 1]")


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def export(rig_dir: Path, textures_dir: Path, out: Path, hair_dir: Path | None = None,
           model_dir: Path | None = None) -> dict:
    """Load and check the rig, textures (and hair) folders, then write the export folder
    ``out``; returns head.json's document. InputError before anything is written on bad input."""
    t0 = time.perf_counter()
    rig = load_rig(rig_dir, textures_dir, model_dir)
    hair = load_hair(hair_dir) if hair_dir is not None else None
    notes = []
    if hair is not None and not len(hair.triangles):
        notes.append(f"{hair_dir}: no hair mesh (bald): nothing to add")
        hair = None
    return write_export(rig, out, hair, load_s=time.perf_counter() - t0, hair_dir=hair_dir, notes=notes)


def write_export(rig: Rig, out: Path, hair: Hair | None = None, load_s: float = 0.0,
                 hair_dir: Path | None = None, notes: list[str] | None = None) -> dict:
    """Write the export folder ``out`` (replaced whole) and return head.json's document
    (``hair_dir``/``notes``: what to record when the hair folder held no mesh)."""
    t0 = time.perf_counter()
    web.three_dir()            # fail before any work when setup has not installed three.js
    meshes = build_meshes(rig)
    t_mesh = time.perf_counter()
    glb, stats = build_glb(rig, meshes, hair)
    t_glb = time.perf_counter()
    with artefacts.atomic_dir(out) as tmp:
        (tmp / "head.glb").write_bytes(glb)
        # OBJ/MTL: the maps beside it under textures/ (hard links to head-textures' when possible)
        used = sorted({p.material for m in meshes for p in m.primitives})
        names = {i: _safe(rig.materials[i].name) for i in used}
        maps, mtl = [], []
        for i in used:
            m = rig.materials[i]
            files = [None if p is None else f"textures/{p.name}" for p in (m.albedo, m.normal)]
            for p, f in zip((m.albedo, m.normal), files):
                if p is not None and f not in maps:
                    _link_or_copy(p, tmp / f)
                    maps.append(f)
            mtl.append((names[i], m, files[0], files[1]))
        if hair is not None:
            f = f"textures/{hair.albedo.name}"
            if f in maps:
                f = f"textures/hair_{hair.albedo.name}"
            _link_or_copy(hair.albedo, tmp / f)
            maps.append(f)
            mtl.append(("hair", Material("hair", ["hair"], 0, hair.albedo, None, "MASK"), f, None))
        normals = unit_normals(rig.neutral, rig.model.triangles)
        write_obj(tmp / "head.obj", "head.mtl", rig.neutral, normals, meshes,
                  [names.get(i, "") for i in range(len(rig.materials))], hair)
        write_mtl(tmp / "head.mtl", mtl)
        viewer_files = web.write_viewer(tmp, "head.glb")
        t_files = time.perf_counter()
        ref = rig.doc["reference"]
        doc = {
            "rig": str(rig.root), "textures": str(rig.textures),
            "hair": str(hair.root) if hair is not None else (str(hair_dir) if hair_dir else None),
            "units": "m", "frame": "model: x = subject's left, y up, z out of the face (glTF's frame)",
            "files": {"glb": "head.glb", "obj": "head.obj", "mtl": "head.mtl", "maps": maps,
                      "viewer": "viewer.html", "viewer_support": viewer_files[1:]},
            "targets": rig.target_names,
            "meshes": stats.meshes,
            "glb": {"bytes": stats.bytes_total, "bytes_images": stats.bytes_images,
                    "morph_eps_m": MORPH_EPS_M,
                    "normal_map": "tangent space, +Y = +v (OpenGL/glTF); TANGENT attribute per vertex, "
                                  "MikkTSpace conventions (xyz along +u, w = bitangent sign)"},
            "reference": {"group": ref.get("group"), "frame": ref.get("frame"),
                          "camera": ref.get("camera", "upright"),
                          "model_to_camera": ref.get("model_to_camera"),
                          "convention": CAMERA_CONVENTION},
            "notes": notes or [],
            "timings": {"load_s": round(load_s, 3), "meshes_s": round(t_mesh - t0, 3), "glb_s": round(t_glb - t_mesh, 3),
                        "files_s": round(t_files - t_glb, 3), "total_s": round(time.perf_counter() - t0 + load_s, 3)},
        }
        artefacts.write_json(tmp / "head.json", doc, FORMAT)
    return doc
