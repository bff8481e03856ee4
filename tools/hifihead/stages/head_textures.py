"""``hifihead head-textures``: the completed head's UV tiles and materials from the face maps."""

from __future__ import annotations

from pathlib import Path

import click


@click.command("head-textures")
@click.argument("head", type=click.Path(path_type=Path))
@click.argument("maps", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Textures folder to write.")
@click.option("--model", "model_dir", type=click.Path(path_type=Path), default=Path("models/ict"), show_default=True,
              help="Model package (the topology's UV tiles).")
@click.option("--head-model", "head_model_dir", type=click.Path(path_type=Path), default=Path("models/head"),
              show_default=True, help="Head model of 'hifihead model build-head' (its tile templates).")
def head_textures(head: Path, maps: Path, out: Path, model_dir: Path, head_model_dir: Path) -> None:
    """Texture the completed head of HEAD with the face maps of MAPS.

    HEAD: a complete-head folder (head.json: the iris); MAPS: a refine-maps folder
    (albedo.exr, normal.exr) or a regional-fit folder (albedo_2048.exr, normal_2048.exr):
    UV tile 0.

    OUT gets textures.json (schema data_schema/head-textures.v1.schema.json: the materials,
    i.e. which parts each map covers in which UV tile and their alpha mode; the seam metric;
    timings) and textures/: tile<k>_albedo.png (sRGB; tile 6, the eyelashes, RGBA) and
    tile<k>_normal.png ((n + 1) / 2, OpenGL Y+) for UV tiles 0-6, and the eye shells' maps.
    Tile 1 (scalp, ears, neck) takes the face's skin colour and meets tile 0 without a seam.
    """
    from ..head.texturing import run

    doc = run(head, maps, out, model_dir, head_model_dir)
    seam = doc["metrics"]["texture_seam_max_8bit"]
    click.echo(f"wrote {out}/textures.json: {len(doc['materials'])} materials, seam "
               + ", ".join(f"{k} {v:.0f}" for k, v in seam.items())
               + f" (8-bit), {doc['timings']['total_s']:.2f} s")
