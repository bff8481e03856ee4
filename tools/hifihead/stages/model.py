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


@model.command("build-albedo")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path),
              help="Albedo package folder to write, e.g. models/albedo.")
@click.option("--resolution", type=int, default=512, show_default=True, help="Map size of the model (UV tile 0).")
@click.option("--components", type=int, default=None, help="Modes to keep [default: maps - 1, e.g. 199 from 200].")
@click.option("--float32", "full", is_flag=True, help="Store the basis as float32 (default float16, half the size).")
def build_albedo(dataset: Path, out: Path, resolution: int, components: int | None, full: bool) -> None:
    """Build the global PCA albedo model from the head dataset DATASET into OUT.

    DATASET: a folder in the head-dataset format (dataset.json, schema
    data_schema/head-dataset.v1.schema.json, with subjects/NNNN/albedo.exr linear-RGB maps of
    UV tile 0), e.g. the synthetic population of 'hifihead synth population'.

    OUT gets albedo.json (schema data_schema/albedo-model.v1.schema.json), mean.exr and
    basis.npy (K, R, R, 3), each mode scaled to one standard deviation.
    """
    from .. import artefacts
    from ..albedo import model as albedo
    from ..errors import InputError
    from ..progress import progress

    if resolution < 8:
        raise click.BadParameter("must be at least 8", param_hint="--resolution")
    paths = albedo.dataset_maps(dataset)
    if len(paths) < 2:
        raise InputError(dataset, f"PCA needs at least two albedo maps, the dataset has {len(paths)}")
    doc = artefacts.read_json(dataset / "dataset.json")
    mean, basis, var = albedo.build(paths, resolution, components,
                                    iterate=lambda ps: progress(ps, "albedo maps", len(ps)))
    source = {"dataset": str(dataset), "n_maps": len(paths), "dataset_resolution": int(doc.get("resolution", 0)),
              "model": doc.get("model")}
    path = albedo.save(out, mean, basis, var, source, half=not full)
    click.echo(f"wrote {path}: {len(basis)} components at {resolution} px "
               f"({100 * float(var[:min(10, len(var))].sum() / max(var.sum(), 1e-30)):.1f}% variance in the first 10)")


@model.command("build-hair")
@click.option("--model", "model_dir", type=click.Path(path_type=Path), default=Path("models/ict"), show_default=True,
              help="Model package whose mean head the styles are generated on.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Hair library folder to write, e.g. models/hair.")
@click.option("--resolution", type=click.IntRange(64, 4096), default=512, show_default=True, help="Texture size per style.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the strand streaks.")
def build_hair(model_dir: Path, out: Path, resolution: int, seed: int) -> None:
    """Generate the hair library (13 styles: bald, buzz, short, side_part, fringe, receding,
    medium, bob_volume, long_straight, long_wavy, ponytail, bun, afro) on the mean head of
    MODEL into OUT.

    OUT gets hair-library.json (schema data_schema/hair-library.v1.schema.json: each style's
    parameters, length class, triangle count), styles/<name>.npz (the mesh on the mean head:
    vertices, normals, uv, triangles), styles/<name>.png (RGBA: strand luminance, alpha =
    coverage) and preview.png (every style from the front, side and back).
    """
    from ..hair import library, styles
    from ..model import package
    from ..progress import progress

    path = library.build(package.load(model_dir), model_dir, out, styles.STYLES, resolution, seed,
                         iterate=lambda xs: progress(xs, "hair styles", len(xs)))
    click.echo(f"wrote {path}: {len(styles.STYLES)} styles")
