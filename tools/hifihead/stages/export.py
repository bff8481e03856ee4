"""``hifihead export``: the rigged head as files engines and DCC tools open."""

from __future__ import annotations

from pathlib import Path

import click


@click.command("export")
@click.argument("rig", type=click.Path(path_type=Path))
@click.option("--textures", "textures_dir", required=True, type=click.Path(path_type=Path),
              help="A 'hifihead head-textures' folder: the head's maps and materials.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Folder to write (replaced if present).")
@click.option("--hair", "hair_dir", type=click.Path(path_type=Path), default=None,
              help="A 'hifihead hair' folder: its mesh joins the export as the mesh 'hair'.")
@click.option("--model", "model_dir", type=click.Path(path_type=Path), default=None,
              help="Model package of the rig's topology (UVs, parts) [default: the one rig.json names].")
def export(rig: Path, textures_dir: Path, out: Path, hair_dir: Path | None, model_dir: Path | None) -> None:
    """Export the rig in RIG (a 'hifihead rig' folder: rig.json, neutral.ply, targets.npy)
    with the maps of --textures for engines and DCC tools. Metres, +Y up, the face towards
    +Z. Output folder DIR (written atomically):

    \b
      head.glb        glTF 2.0 binary: meshes head (skin), eyeball_left/right, teeth,
                      gums_tongue, eyelashes (and hair); PBR materials with the albedo
                      (sRGB) and tangent-space normal maps embedded; the rig's blendshapes
                      as morph targets named in mesh.extras.targetNames
      head.obj/.mtl   the neutral head as Wavefront OBJ, maps under textures/
      textures/       the PNG maps the MTL names
      head.json       files, target names, per-mesh counts, GLB size, the reference (front)
                      frame's 4x4 model -> camera transform (OpenCV axes) and which camera
                      (schema data_schema/export.v1.schema.json)
      viewer.html     three.js viewer (orbit, a slider per blendshape) with three/ beside it;
                      serve DIR (python3 -m http.server 8000 --bind 127.0.0.1) and open
                      http://127.0.0.1:8000/viewer.html
    """
    from ..export.write import export as write

    doc = write(rig, textures_dir, out, hair_dir, model_dir)
    click.echo(f"export: {out}/head.glb ({doc['glb']['bytes'] / 1e6:.1f} MB, {len(doc['targets'])} targets) "
               f"in {doc['timings']['total_s']:.2f} s", err=True)
