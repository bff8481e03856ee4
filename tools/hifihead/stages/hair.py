"""``hifihead hair``: hair for the head, chosen from the hair library by what the views show."""

from __future__ import annotations

import time
from pathlib import Path

import click

FORMAT = "hifihead.hair/1"


@click.command("hair")
@click.argument("views", type=click.Path(path_type=Path))
@click.argument("rig", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output folder.")
@click.option("--library", "library_dir", type=click.Path(path_type=Path), default=Path("models/hair"), show_default=True,
              help="Hair library package ('hifihead model build-hair').")
@click.option("--optimize", "optimize_dir", type=click.Path(path_type=Path), default=None,
              help="optimize folder with the views' poses and lighting [default: RIG/../optimize].")
@click.option("--model", "model_dir", type=click.Path(path_type=Path), default=Path("models/ict"), show_default=True,
              help="Model package of the head's topology (parts, landmarks).")
@click.option("--resolution", type=click.IntRange(64, 4096), default=512, show_default=True, help="hair_albedo.png size.")
@click.option("--style", "force_style", default=None,
              help="Use this library style instead of the estimated one (attributes, colour and fit as usual).")
@click.option("--seed", type=int, default=0, show_default=True)
def hair(views, rig, out, library_dir, optimize_dir, model_dir, resolution, force_style, seed) -> None:
    """Estimate the hair of the person in VIEWS (a select-frames folder) and fit a library
    style to RIG's neutral head (RIG: a rig folder with rig.json and neutral.ply, or a
    complete-head folder with head.json and head.ply: the same mesh, so that the workflow runs
    hair beside the rig).

    Per view a hair mask (MediaPipe selfie segmentation, the face's skin colour, the fitted
    head and depth); from them the hairline height, length class, volume, tie (ponytail /
    bun) and the colour de-lit with optimize's SH (linear RGB and melanin). The nearest style
    is regenerated on the head; no hair vertex lies inside the skin. Bald is the fallback
    (no hair seen, no person, a broken library), stated in hair.json.

    Writes OUT/hair.json (format hifihead.hair/1: style, attributes, colour, scale, metrics,
    files), OUT/hair.npz (vertices, normals, uv, triangles; model coordinates, metres; empty
    when bald), OUT/hair_albedo.png (RGBA sRGB, alpha = coverage), OUT/masks/<group>.png (the
    hair mask of each view), OUT/overlay.png (the masks over the views) and OUT/preview.png
    (the fitted hair on the head).
    """
    import numpy as np

    from .. import artefacts
    from ..errors import InputError
    from ..hair import colour as hair_colour
    from ..hair import estimate, fit, library, preview, shells
    from ..model import package
    from ..parallel import one_blas_thread

    t0 = time.perf_counter()
    model = package.load(model_dir)
    doc, ply = ("head.json", "head.ply") if (rig / "head.json").is_file() and not (rig / "rig.json").is_file() \
        else ("rig.json", "neutral.ply")
    artefacts.read_json(rig / doc)
    mesh = artefacts.read_ply(rig / ply)
    if len(mesh["vertices"]) != model.n_vertices:
        raise InputError(rig / ply, f"{len(mesh['vertices'])} vertices, the model has {model.n_vertices}")
    optimize_dir = optimize_dir or rig.parent / "optimize"
    opt = artefacts.read_json(optimize_dir / "optimize.json", "hifihead.optimize/1")
    tris, parts, skin_t, lm_idx = library.model_head(model)
    verts = np.asarray(mesh["vertices"], np.float64)
    head = estimate.Head(verts, tris, parts, verts[lm_idx])
    view_list = estimate.load_views(views, opt)

    notes: list[str] = []
    try:
        lib = library.load(library_dir)
        styles = lib.styles
    except InputError as e:
        lib, styles = None, []
        notes.append(f"hair library unusable, bald fallback: {e}")
    seg = estimate.PersonSegmenter()
    try:
        with one_blas_thread():     # per-pixel (N, 3) colour products: OpenBLAS threads only spin
            analyses = estimate.analyse_views(view_list, head, [seg(v.color) for v in view_list])
    finally:
        seg.close()
    t_masks = time.perf_counter()
    attrs = estimate.summarise(view_list, analyses, head)
    notes += attrs.notes
    costs: dict[str, float] = {}
    chosen = None
    fallback = notes[0] if lib is None else None
    if styles:
        best, costs = fit.choose(attrs, styles)
        if force_style is not None:
            named = {s.name: s for s in styles}
            if force_style not in named:
                raise click.BadParameter(f"not in the library ({', '.join(named)})", param_hint="--style")
            best = named[force_style]
        chosen = best if best.volume > 0 else None
        if chosen is None and attrs.hair_pixels == 0:
            fallback = "no hair pixels in any view" + (f" ({'; '.join(attrs.notes)})" if attrs.notes else "")
    colour = np.asarray(attrs.colour_linear if attrs.colour_linear is not None else [0.05, 0.035, 0.025])
    if chosen is not None:
        params = fit.fitted_params(chosen, attrs)
        hair_mesh = shells.generate(verts, skin_t, verts[lm_idx], params, resolution=resolution, seed=seed)
        style_name = chosen.name
    else:
        params = None
        hair_mesh = shells.HairMesh.empty(resolution)
        style_name = "bald"
    inside = shells.inside_count(hair_mesh.vertices, shells.Skin(verts, skin_t))
    eu, ph = hair_colour.to_melanin(colour)
    t_fit = time.perf_counter()

    with artefacts.atomic_dir(out) as tmp:
        np.savez_compressed(tmp / "hair.npz", vertices=hair_mesh.vertices.astype(np.float32),
                            normals=hair_mesh.normals.astype(np.float32), uv=hair_mesh.uv.astype(np.float32),
                            triangles=hair_mesh.triangles.astype(np.int32))
        artefacts.write_image(tmp / "hair_albedo.png", fit.albedo_rgba(hair_mesh, colour))
        (tmp / "masks").mkdir()
        tiles = []
        for v, a in zip(view_list, analyses):
            artefacts.write_image(tmp / "masks" / f"{a.group}.png", a.hair.astype(np.uint8) * 255)
            tiles.append(_overlay(v.color, a))
        artefacts.write_image(tmp / "overlay.png", preview.sheet(tiles, [a.group for a in analyses], len(tiles)))
        pics = [preview.render(verts, tris, hair_mesh, colour, yaw, 256) for yaw in (0, 70, 160)]
        artefacts.write_image(tmp / "preview.png", preview.sheet(pics, [style_name, "", ""], 3))
        artefacts.write_json(tmp / "hair.json", {
            "style": style_name,
            "length_class": "bald" if chosen is None else chosen.length_class,
            "chosen_by": "estimate" if force_style is None else "--style",
            "fallback": fallback,
            "notes": notes,
            "attributes": attrs.to_json(),
            "params": None if params is None else params.to_json(),
            "style_costs": costs,
            "colour": {"linear": [round(float(c), 5) for c in colour],
                       "srgb8": [int(round(255 * float(c))) for c in np.clip(fit.srgb_encode(colour), 0, 1)],
                       "measured": attrs.colour_linear is not None,
                       "eumelanin": round(eu, 4), "pheomelanin": round(ph, 4),
                       "pheomelanin_share": round(ph / max(eu + ph, 1e-9), 4)},
            "scale": round(fit.scale_to_mean(verts, np.asarray(model.mean), skin_t, lm_idx), 4),
            "material": {"name": "hair", "albedo": "hair_albedo.png", "alpha": "MASK", "alpha_cutoff": preview.ALPHA_CUTOFF,
                         "double_sided": True},
            "metrics": {"n_vertices": int(len(hair_mesh.vertices)), "n_triangles": int(len(hair_mesh.triangles)),
                        "inside_vertices": inside, "pushed_out": hair_mesh.pushed_out},
            "files": {"mesh": "hair.npz", "albedo": "hair_albedo.png", "overlay": "overlay.png", "preview": "preview.png",
                      "masks": {a.group: f"masks/{a.group}.png" for a in analyses}},
            "inputs": {"views": str(views), "rig": str(rig), "optimize": str(optimize_dir), "library": str(library_dir),
                       "model": str(model_dir)},
            "timings": {"masks_s": round(t_masks - t0, 3), "fit_s": round(t_fit - t_masks, 3),
                        "total_s": round(time.perf_counter() - t0, 3)},
        }, FORMAT)
    click.echo(f"wrote {out}: {style_name} ({attrs.length_class}), hairline {attrs.hairline_m}, volume "
               f"{attrs.volume_m * 1000:.0f} mm, colour {[round(float(c), 3) for c in colour]}, "
               f"{len(hair_mesh.triangles)} triangles, {inside} vertices inside the skin")


def _overlay(color, analysis):
    """The view with its hair mask tinted red and the fitted head's outline in green."""
    import cv2
    import numpy as np

    img = color.astype(np.float32).copy()
    m = analysis.hair
    img[m] = 0.45 * img[m] + 0.55 * np.array([255, 40, 40])
    edge = cv2.morphologyEx(analysis.head.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
    img[edge] = (60, 230, 60)
    return np.clip(img, 0, 255).astype(np.uint8)
