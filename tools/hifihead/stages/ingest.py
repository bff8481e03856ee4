"""``hifihead ingest``: convert any supported RGB-D capture into a canonical capture folder."""

from __future__ import annotations

from pathlib import Path

import click

from ..capture import formats


@click.command()
@click.argument("src", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Capture folder to write (replaced if present).")
@click.option("--format", "fmt", type=click.Choice(["auto", *formats.NAMES]), default="auto", show_default=True,
              help="Input format; auto detects it.")
@click.option("--rotate", type=click.Choice(["auto", "0", "90", "180", "270"]), default="auto", show_default=True,
              help="Degrees clockwise that turn stored frames upright; auto uses what the format implies.")
def ingest(src: tuple[Path, ...], out: Path, fmt: str, rotate: str) -> None:
    """Convert SRC into the canonical capture folder OUT.

    SRC is one of: a Record3D export (.r3d; TrueDepth or LiDAR), one or more iPhone
    Portrait-mode photos with depth (.heic/.jpg; e.g. front, left, right and chin-up stills),
    a folder in the hifi3dface reference layout (*.jpg colour + *.png depth), or a folder of
    colour images with 16-bit PNG or EXR depth and an intrinsics.json.

    OUT gets capture.json (schema data_schema/capture.v1.schema.json), color/, depth/ (EXR,
    metres) and, where the sensor gives it, confidence/. Nothing is written if the input is bad.
    """
    rotation = None if rotate == "auto" else int(rotate)
    manifest_path = formats.ingest(list(src), out, fmt=fmt, rotation_to_upright=rotation)
    click.echo(f"wrote {manifest_path}")
