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


@model.command("build-texture-bases")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path),
              help="Texture-bases package folder to write, e.g. models/texture.")
@click.option("--model", "model_dir", type=click.Path(path_type=Path), default=Path("models/ict"), show_default=True,
              help="Model package whose UVs and landmarks define the regions.")
@click.option("--lo", type=int, default=512, show_default=True, help="Fitting resolution (the de-lit unwrap's).")
@click.option("--hi", type=int, default=2048, show_default=True, help="Output resolution (a multiple of --lo).")
@click.option("--components", type=int, default=32, show_default=True,
              help="Modes kept per region (at most heads - 1): size and synthesis time grow with it "
                   "(40 heads at 2048: ~6 MiB per region-mode, synthesis ~1.5 s CPU for 39).")
def build_texture_bases(dataset: Path, out: Path, model_dir: Path, lo: int, hi: int, components: int | None) -> None:
    """Build the regional pyramid bases from the head dataset DATASET into OUT.

    DATASET: a head-dataset folder (dataset.json, subjects/NNNN/albedo.exr and normal.exr of
    UV tile 0), e.g. 'hifihead synth heads'. The face tile is split into 8 regions by kind
    of detail (brows, eyes, nose, lips, cheeks, forehead, beard, rest); per region one PCA of
    the heads' (albedo LO, albedo HI, normal HI) texels, streamed (memory: one chunk of all
    heads, not the dataset).

    OUT gets texture-bases.json (schema data_schema/texture-bases.v1.schema.json),
    regions.npz and regions.png (the region labels), mean.npy, basis_<region>.npy (float16,
    one std per mode) and tv.npz (the fit's precomputed total-variation matrix).
    """
    from ..model import package
    from ..progress import progress
    from ..texture import bases

    if lo < 8:
        raise click.BadParameter("must be at least 8", param_hint="--lo")
    if hi < lo or hi % lo:
        raise click.BadParameter(f"must be a multiple of --lo ({lo})", param_hint="--hi")
    if components is not None and components < 1:
        raise click.BadParameter("must be at least 1", param_hint="--components")
    m = package.load(model_dir)
    path = bases.build_from_dataset(m, dataset, out, lo, hi, components,
                                    iterate=lambda ids: progress(ids, "heads", len(ids)))
    doc = bases.load(out).manifest
    size = sum(f.stat().st_size for f in Path(out).iterdir())
    click.echo(f"wrote {path}: 8 regions, {sum(r['n_components'] for r in doc['regions'])} modes, "
               f"{lo}/{hi} px, {size / 2**20:.1f} MiB")
