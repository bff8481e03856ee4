"""``hifihead baseline KIND VIEWS --out DIR``: the baselines fitting is judged against.

Output folder (written atomically)::

    DIR/
      baseline.json     schema data_schema/baseline.v1.schema.json (format hifihead.baseline/1)
      mesh_front.ply    the baseline's face in the front view's upright camera frame, metres
      mesh_front.json   sidecar {"reference_frame": FRAME, "camera": "upright"} for 'hifihead score geometry'
"""

from __future__ import annotations

from pathlib import Path

import click


@click.command("baseline")
@click.argument("kind", type=click.Choice(["mean-face", "oracle", "nicp"]))
@click.argument("views", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Folder to write (replaced if present).")
@click.option("--model", "model_dir", type=click.Path(path_type=Path), default=Path("models/ict"), show_default=True,
              help="Morphable-model package (its mean face; for oracle also its identity basis).")
@click.option("--truth", "truth_dir", type=click.Path(path_type=Path), default=None,
              help="oracle: the capture's ground-truth folder (truth.json of 'hifihead synth capture').")
def baseline(kind: str, views: Path, out: Path, model_dir: Path, truth_dir: Path | None) -> None:
    """Compute baseline KIND on the views selected in VIEWS (a select-frames folder).

    \b
    mean-face  the model's mean face, similarity-aligned (with scale) to the front view's face
               depth: landmark Umeyama, then robust similarity ICP of the depth points
    oracle     the model's identity basis fitted directly to the ground-truth face surface
               (closest points both ways, ridge least squares + rigid pose): the basis's limit
    nicp       optimal-step non-rigid ICP of the mean face region onto the fused depth of all
               selected views (moved into the front frame by views.json's front_to_view)
    """
    from ..fitting import baselines

    doc = baselines.run(kind, views, out, model_dir, truth_dir)
    click.echo(f"wrote {out / 'baseline.json'}: {kind}, {doc['n_vertices']} vertices, "
               f"{doc['timings']['total_s']:.1f} s")
