"""``hifihead synth ...``: synthetic data with ground truth (head populations, captures)."""

from __future__ import annotations

from pathlib import Path

import click

from ..progress import progress
from ..synth import population
from .synth_capture import capture


@click.group()
def synth() -> None:
    """Synthetic heads and captures with ground truth."""


@synth.command("heads")
@click.option("--model", "model_dir", required=True, type=click.Path(path_type=Path),
              help="Model package folder, e.g. models/ict (from 'hifihead model import-ict').")
@click.option("--n", "n", required=True, type=int, help="Population size: subjects 0..n-1.")
@click.option("--seed", default=0, show_default=True, type=int, help="Population seed.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Dataset folder, e.g. data/population.")
@click.option("--resolution", default=2048, show_default=True, type=int, help="Albedo and normal map size (texels).")
@click.option("--first", default=0, show_default=True, type=int, help="First subject of this shard.")
@click.option("--count", default=None, type=int, help="Subjects in this shard (default: from --first to n-1).")
@click.option("--no-index", is_flag=True,
              help="Never write OUT/dataset.json (shard jobs of a workflow; a final run without the flag indexes).")
def heads(model_dir: Path, n: int, seed: int, out: Path, resolution: int, first: int, count: int | None,
          no_index: bool) -> None:
    """Generate a population of textured synthetic heads into OUT.

    Subject i depends only on (SEED, i): a random ICT identity plus local shape detail the
    model cannot represent, a spectral skin albedo (light to dark), brows, pores, wrinkles,
    optional freckles and stubble, and a matching tangent-space normal map. Each subject is
    written to OUT/subjects/NNNN/ atomically (mesh.ply, albedo.exr, normal.exr, previews,
    params.json); finished subjects are skipped, so an interrupted run resumes and shards
    (--first/--count) can run in parallel. OUT/dataset.json (schema
    data_schema/head-dataset.v1.schema.json) is written once all N subjects are there,
    by whichever run completes them, unless --no-index is given.
    """
    summary = population.generate(model_dir, out, n, seed=seed, resolution=resolution, first=first,
                                  count=count, progress=progress, index=not no_index)
    click.echo(f"wrote {summary.written} subject(s), skipped {summary.skipped} already there, into {out}")
    if no_index:
        click.echo("--no-index: dataset.json not written")
    elif summary.dataset_json is not None:
        click.echo(f"wrote {summary.dataset_json}")
    else:
        click.echo(f"{summary.missing} of {n} subjects still missing: dataset.json follows when all are there")


synth.add_command(capture)
