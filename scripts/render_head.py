"""Render a complete-head folder with its textures to PNG, to look at seams and parts.

    python scripts/render_head.py HEAD_DIR OUT.png [--textures TEXTURES_DIR] [--yaw 0 40 -40 180]

TEXTURES_DIR: the head's head-textures folder (default: head-textures beside HEAD_DIR).
A numpy z-buffer render (``render.zbuffer``) of head.ply with every material's albedo
sampled at the interpolated UVs (bilinear), Lambert-shaded by a light at the camera;
alpha-masked parts (lashes) are alpha-tested, blended ones (eye occlusion/blend) left out.
The camera looks at the head from the front (model +z) at 0.45 m, turned by --yaw degrees.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from hifihead import artefacts
from hifihead.color import srgb_decode, srgb_encode
from hifihead.geometry import vertex_normals
from hifihead.head.textures import sample
from hifihead.model import package
from hifihead.render.uv import uv_to_pixel
from hifihead.render.zbuffer import rasterize


def render(head_dir: Path, textures_dir: Path, yaw_deg: float, size: int = 480) -> np.ndarray:
    doc = artefacts.read_json(head_dir / "head.json")
    materials = artefacts.read_json(textures_dir / "textures.json")["materials"]
    model = package.load(doc["model"])
    v = artefacts.read_ply(head_dir / "head.ply")["vertices"].astype(np.float64)
    centre = v[model.vertex_sets["face"]].mean(0)
    a = np.radians(yaw_deg)
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    # model -> OpenCV camera: x right, y down, z forward; the head at 0.45 m
    cam = ((v - centre) @ rot.T) * np.array([1, -1, -1]) + np.array([0, 0, 0.45])
    f = size * 1.6
    xy = np.stack([f * cam[:, 0] / cam[:, 2] + size / 2, f * cam[:, 1] / cam[:, 2] + size / 2], axis=1)
    normals = vertex_normals(cam, model.triangles)
    img = np.full((size, size, 3), 0.15, np.float32)
    zbuf = np.full((size, size), np.inf)
    part_of = {p: i for i, p in enumerate(model.part_names)}
    tile_of = np.floor(model.uv[model.triangle_uv, 0].mean(1)).astype(int)
    for alpha_pass in ("OPAQUE", "MASK"):
        for mat in materials:
            if mat["alpha"] != alpha_pass:
                continue
            tris = np.flatnonzero(np.isin(model.triangle_part, [part_of[p] for p in mat["parts"]]) & (tile_of == mat["tile"]))
            frags = rasterize(xy, model.triangles[tris], size, size, depth=cam[:, 2])
            hit = frags.triangle >= 0
            t = tris[frags.triangle[hit]]
            b = frags.bary[hit]
            z = frags.depth[hit]
            tex = artefacts.read_image(textures_dir / mat["albedo"])
            r = tex.shape[0]
            uv = (model.uv[model.triangle_uv[t]] * b[..., None]).sum(1)
            px = uv_to_pixel(uv, r, mat["tile"]).astype(np.float32)
            col = sample(tex.astype(np.float32) / 255, px)
            n = (normals[model.triangles[t]] * b[..., None]).sum(1)
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
            light = np.clip(-(n @ np.array([0.3, -0.3, 1.0]) / np.linalg.norm([0.3, -0.3, 1.0])), 0.05, 1)
            rows, cols = np.nonzero(hit)
            keep = z < zbuf[rows, cols]
            if col.shape[1] == 4:
                keep &= col[:, 3] > 0.5
            rgb = srgb_decode(col[:, :3]) * (0.25 + 0.75 * light)[:, None]
            img[rows[keep], cols[keep]] = rgb[keep]
            zbuf[rows[keep], cols[keep]] = z[keep]
    return np.round(srgb_encode(img) * 255).astype(np.uint8)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("head", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--textures", type=Path, default=None, help="head-textures folder [default: beside HEAD_DIR]")
    ap.add_argument("--yaw", type=float, nargs="+", default=[0.0, 50.0, -50.0, 180.0])
    ap.add_argument("--size", type=int, default=480)
    args = ap.parse_args()
    textures = args.textures or args.head.parent / "head-textures"
    artefacts.write_image(args.out, np.hstack([render(args.head, textures, y, args.size) for y in args.yaw]))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
