"""``hifihead report``: one page a person reads at a glance, over a capture's results."""

from __future__ import annotations

from pathlib import Path

import click


@click.command("report")
@click.argument("capture", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Folder to write (replaced if present).")
@click.option("--title", default=None, help="Page title (default: the capture folder's name).")
def report(capture: Path, out: Path, title: str | None) -> None:
    """Write a self-contained report of CAPTURE (a RESULTS/CAPTURE folder holding the stages'
    folders: capture/, views/, fit-init/, optimize/, regional-fit/, refine-maps/, head/, rig/,
    hair/, export/, score/). Stages that have not run are listed as not run.

    \b
    Output folder OUT (written atomically):
      index.html    opens from disk, no server or network: per-stage status and timings,
                    the contact sheet, fit overlays and renders, the maps, the completed
                    head's textures, the hair, the geometry error map and scores when a
                    score/ folder exists, and the 3D viewer of export/head.glb with a slider
                    per blendshape (three.js and the GLB inlined)
      report.json   the same as data (schema data_schema/report.v1.schema.json)
    """
    from .. import report as R

    doc = R.write_report(capture, out, title)
    done = sum(s["status"] == "done" for s in doc["stages"])
    click.echo(f"wrote {out / 'index.html'}: {done} of {len(doc['stages'])} stages present")
