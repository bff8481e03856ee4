"""``hifihead rig``: the 52 ARKit blendshapes of a completed head (paper Sec. "Expression Rigging")."""

from __future__ import annotations

from pathlib import Path

import click


@click.command("rig")
@click.argument("head", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Folder to write (replaced if present).")
@click.option("--model", "model_dir", type=click.Path(path_type=Path), default=Path("models/ict"), show_default=True,
              help="ICT model package whose expression shapes are transferred.")
@click.option("--method", type=click.Choice(["additive", "deformation-transfer"]), default="additive",
              show_default=True, help="How ICT's shapes reach this head (docs/rig.md: chosen by measurement).")
def rig(head: Path, out: Path, model_dir: Path, method: str) -> None:
    """Transfer ICT's FACS expression shapes to the completed head in HEAD (a complete-head
    folder: head.json, head.ply) as the 52 ARKit blendshapes, in ARKit's order
    (eyeBlinkLeft ... tongueOut): browInnerUp and cheekPuff merged from ICT's halves,
    tongueOut authored from the tongue, eyeLook* rotating the eyeballs, jaw shapes moving
    lower teeth, gums and tongue rigidly about the jaw pivot. Output folder DIR (atomic):

    \b
      rig.json     method, the 52 target names, name table (ARKit -> ICT source, how),
                   eye centres, gaze angles, jaw pivot, the head's reference (front)
                   frame, metrics (lid gap at eyeBlink, lip gap at mouthClose, eyelid
                   penetration, self-intersections at the extremes), timings
                   (schema data_schema/rig.v2.schema.json)
      neutral.ply  the neutral head (= head.ply), model coordinates, metres
      targets.npy  (52, N, 3) float32 offsets from neutral at weight 1, metres

    The textures are not the rig's: 'hifihead export' takes them from head-textures.
    """
    from ..rig.pipeline import run

    doc = run(head, out, model_dir, method)
    m = doc["metrics"]
    click.echo(f"rig: {out} ({method}; lid gap {m['lid_gap_mm']['eyeBlinkLeft']:.2f}/"
               f"{m['lid_gap_mm']['eyeBlinkRight']:.2f} mm, lip gap {m['lip_gap_mm']['mouthClose']:.2f} mm, "
               f"{doc['timings']['total_s']:.2f} s)")
