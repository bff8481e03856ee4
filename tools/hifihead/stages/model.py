"""``hifihead model ...``: build and import morphable-model packages."""

from __future__ import annotations

from pathlib import Path

import click

from ..model import ict


@click.group()
def model() -> None:
    """Morphable-model packages (shape bases, topology, regions)."""


@model.command("import-ict")
@click.argument("src", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Model package folder to write, e.g. models/ict.")
def import_ict(src: Path, out: Path) -> None:
    """Import the ICT Face Model Light from SRC into the model package OUT.

    SRC: a checkout of ICT-FaceKit, its FaceXModel/ folder, or an archive of either
    (.tar.xz, .tar.gz, .zip, e.g. GitHub's source archive), read directly.

    OUT gets model.json (schema data_schema/model-package.v1.schema.json), the mean mesh
    (PLY, metres), topology.npz, identity and expression bases (.npy, metres per unit
    coefficient), vertex_sets.json, regions.npz, symmetry.npy and the model's LICENSE.
    """
    path = ict.import_ict(src, out)
    click.echo(f"wrote {path}")


@model.command("fetch-ict")
@click.option("--download-dir", type=click.Path(path_type=Path), default=Path("data/downloads"), show_default=True,
              help="Where to keep the downloaded archive.")
def fetch_ict(download_dir: Path) -> None:
    """Find ICT-FaceKit, downloading it when needed, and print its path.

    Looks at $HIFIHEAD_ICT_FACEKIT, then ../shared/data/ict-facekit/ beside the checkout, then
    DOWNLOAD_DIR; downloads GitHub's archive of the tested revision when none is there.
    """
    click.echo(ict.locate_source(Path.cwd(), download_dir))
