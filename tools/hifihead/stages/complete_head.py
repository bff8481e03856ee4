"""``hifihead complete-head``: full head, eyes and teeth from the fitted face."""

from __future__ import annotations

from pathlib import Path

import click


@click.command("complete-head")
@click.argument("views", type=click.Path(path_type=Path))
@click.argument("optimize", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Head folder to write.")
@click.option("--model", "model_dir", type=click.Path(path_type=Path), default=Path("models/ict"), show_default=True,
              help="Model package (the topology of optimize's mesh).")
@click.option("--head-model", "head_dir", type=click.Path(path_type=Path), default=Path("models/head"),
              show_default=True, help="Head model of 'hifihead model build-head'.")
@click.option("--ridge", type=float, default=3.0, show_default=True,
              help="Head-model regression prior (1: a 1 mm residual weighs one std of a mode).")
@click.option("--back-weight", type=float, default=0.0, show_default=True,
              help="Weight of a reference back head (the population mean) on region B against the face on D "
                   "(the paper's variant: 1; see docs/head.md).")
def complete_head(views: Path, optimize: Path, out: Path, model_dir: Path, head_dir: Path,
                  ridge: float, back_weight: float) -> None:
    """Complete the fitted head of OPTIMIZE into a full head with eyes and teeth.

    VIEWS: select-frames folder (the front view's image and iris landmarks); OPTIMIZE: its
    optimize folder (mesh.ply, optimize.json: identity, front-view pose and lighting).

    OUT gets head.json (schema data_schema/head.v2.schema.json: parts' transforms, jaw pivot,
    iris, metrics, timings) and head.ply (all vertices of the model topology, model
    coordinates, metres). Its textures are 'hifihead head-textures' HEAD MAPS's.
    """
    from ..head.pipeline import Settings, run

    doc = run(views, optimize, out, model_dir, head_dir, Settings(ridge=ridge, back_weight=back_weight))
    m = doc["metrics"]
    click.echo(f"wrote {out}/head.json: face change {m['face_change_mm']:.3f} mm, seam {m['seam_angle_deg_max']:.1f} deg, "
               f"eye penetration {m['eye_penetration_mm']['neutral']:.2f}/{m['eye_penetration_mm']['blink']:.2f} mm, "
               f"teeth outside lips {m['teeth_outside_lips']}, {doc['timings']['total_s']:.2f} s")
