"""The hair library package (``hifihead model build-hair``): every style of ``styles.STYLES``
generated on the model's mean head, with its parameters, and a preview sheet.

    models/hair/hair-library.json   format hifihead.hair-library/1 (schema
                                    data_schema/hair-library.v1.schema.json)
    models/hair/styles/<name>.npz   vertices (H, 3) f32 m, normals (H, 3), uv (H, 2), triangles (T, 3) i32
    models/hair/styles/<name>.png   RGBA: grey = strand luminance / 1.25 (linear), alpha = coverage
    models/hair/preview.png         every style from the front, the side and the back

The stage regenerates the chosen style on the subject's own head from the parameters stored
here (so the hair follows that scalp), the meshes here are the styles on the mean head.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import artefacts
from ..errors import InputError
from . import preview, shells
from .styles import StyleParams

FORMAT = "hifihead.hair-library/1"
PREVIEW_COLOUR = np.array([0.10, 0.055, 0.03])  # linear RGB of the preview sheet's hair
_OVERLAY_PARTS = ("eye_occlusion_left", "eye_occlusion_right", "eye_blend_left", "eye_blend_right",
                  "lacrimal_left", "lacrimal_right", "eyelashes_left", "eyelashes_right")


@dataclass
class Library:
    root: Path
    doc: dict
    styles: list[StyleParams]

    def mesh(self, name: str) -> shells.HairMesh:
        """A style's mesh on the mean head (with its texture)."""
        entry = next(s for s in self.doc["styles"] if s["name"] == name)
        z = np.load(self.root / entry["mesh"])
        tex = artefacts.read_image(self.root / entry["texture"]).astype(np.float32) / 255.0
        return shells.HairMesh(z["vertices"], z["normals"], z["uv"], z["triangles"], tex[..., 3], tex[..., 0] * 1.25)


def model_head(model) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Render triangles (F, 3) without overlay parts, their part names (F,), skin triangles
    and the 68 landmark indices of a model package."""
    parts = np.array(model.part_names)[model.triangle_part]
    keep = ~np.isin(parts, _OVERLAY_PARTS)
    skin = np.isin(parts, ("face", "head_neck"))
    return model.triangles[keep], parts[keep], model.triangles[skin], np.asarray(model.vertex_sets["landmarks68"])


def build(model, model_dir: Path, out: Path, styles: tuple[StyleParams, ...], resolution: int = 512,
          seed: int = 0, iterate=lambda xs: xs) -> Path:
    """Generate every style on the model's mean head and write the package to ``out``."""
    tris, _, skin_t, lm_idx = model_head(model)
    verts = np.asarray(model.mean, np.float64)
    lm = verts[lm_idx]
    skin = shells.Skin(verts, skin_t)
    entries, images, labels = [], [], []
    with artefacts.atomic_dir(out) as tmp:
        (tmp / "styles").mkdir()
        for k, style in enumerate(iterate(list(styles))):
            mesh = shells.generate(verts, skin_t, lm, style, resolution=resolution, seed=seed + k)
            np.savez_compressed(tmp / "styles" / f"{style.name}.npz", vertices=mesh.vertices, normals=mesh.normals,
                                uv=mesh.uv, triangles=mesh.triangles)
            grey = np.clip(mesh.luminance / 1.25, 0, 1)
            rgba = np.stack([grey, grey, grey, mesh.coverage], -1)
            artefacts.write_image(tmp / "styles" / f"{style.name}.png", (rgba * 255 + 0.5).astype(np.uint8))
            entries.append({"name": style.name, "length_class": style.length_class, "params": style.to_json(),
                            "mesh": f"styles/{style.name}.npz", "texture": f"styles/{style.name}.png",
                            "n_vertices": int(len(mesh.vertices)), "n_triangles": int(len(mesh.triangles)),
                            "pushed_out": mesh.pushed_out, "inside_vertices": shells.inside_count(mesh.vertices, skin)})
            for yaw in (0, 70, 160):
                images.append(preview.render(verts, tris, mesh, PREVIEW_COLOUR, yaw, 220))
                labels.append(style.name if yaw == 0 else "")
        artefacts.write_image(tmp / "preview.png", preview.sheet(images, labels, 9))
        artefacts.write_json(tmp / "hair-library.json", {
            "model": str(model_dir), "resolution": resolution, "seed": seed, "representation":
            "layered shells with an alpha (coverage) texture; glTF alphaMode MASK, cutoff 0.5",
            "styles": entries, "preview": "preview.png"}, FORMAT)
    return out / "hair-library.json"


def load(root: Path) -> Library:
    """The library at ``root``; InputError when it is missing or broken."""
    root = Path(root)
    path = root / "hair-library.json"
    if not path.is_file():
        raise InputError(path, "no hair library here (build one with 'hifihead model build-hair')")
    try:
        doc = artefacts.read_json(path, FORMAT)
        styles = [StyleParams(**s["params"]) for s in doc["styles"]]
    except (ValueError, KeyError, TypeError) as e:
        raise InputError(path, f"broken hair library ({e})") from None
    for s in doc["styles"]:
        for key in ("mesh", "texture"):
            if not (root / s[key]).is_file():
                raise InputError(root / s[key], "file of the hair library missing")
    if not styles:
        raise InputError(path, "the hair library has no styles")
    return Library(root, doc, styles)
