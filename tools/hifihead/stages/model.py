"""``hifihead model ...``: build and import morphable-model packages."""

from __future__ import annotations

import time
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


@model.command("build-head")
@click.argument("population", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Head-model folder to write, e.g. models/head.")
@click.option("--model", "model_dir", type=click.Path(path_type=Path), default=Path("models/ict"), show_default=True,
              help="Model package of the population's meshes.")
@click.option("--components", type=int, default=None, help="Modes to keep [default: heads - 1].")
@click.option("--template-resolution", type=int, default=512, show_default=True,
              help="Size of the UV-tile templates (tiles 1-6).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the templates' skin mottling.")
def build_head(population: Path, out: Path, model_dir: Path, components: int | None, template_resolution: int,
               seed: int) -> None:
    """Build the head model (plain PCA over regions B u C) from the head dataset POPULATION.

    POPULATION: a head dataset (dataset.json, schema data_schema/head-dataset.v1.schema.json)
    whose subjects/NNNN/mesh.ply are full heads in the model's topology, e.g. 'hifihead synth
    heads'.

    OUT gets head-model.json (schema data_schema/head-model.v1.schema.json), shape.npz (B u C
    vertex ids, mean, basis at one std per mode) and templates.npz (UV tiles 1-6 from the
    population's part colours, the eyelash coverage).
    """
    from ..head import model as head_model
    from ..model import package

    if template_resolution < 16:
        raise click.BadParameter("must be at least 16", param_hint="--template-resolution")
    built = head_model.build(package.load(model_dir), population, components, template_resolution, seed)
    path = head_model.save(out, built)
    v = built.variance
    click.echo(f"wrote {path}: {built.n_components} modes over {len(built.vertices)} vertices "
               f"({100 * float(v[:min(10, len(v))].sum() / max(v.sum(), 1e-30)):.1f}% variance in the first 10)")


@model.command("combine")
@click.argument("augmented", type=click.Path(path_type=Path, exists=True, file_okay=False))
@click.option("--base", "base_dir", type=click.Path(path_type=Path), default=Path("models/ict"), show_default=True,
              help="Model package whose whole-head modes come first (the one AUGMENTED was built from).")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Package folder to write.")
@click.option("--max-modes", type=int, default=None,
              help="Keep at most this many augmented directions, the largest [default: all].")
def combine(augmented: Path, base_dir: Path, out: Path, max_modes: int | None) -> None:
    """One shape basis from BASE's whole-head modes and the augmented face basis AUGMENTED.

    AUGMENTED: a 'hifihead build-3dmm' package. OUT is a package like it whose identity.npy is
    BASE's modes (unchanged, first) followed by the augmented modes' part on face_A that BASE's
    modes do not span (orthogonalised, re-diagonalised: one standard deviation each), carried
    over intermediate_C by a biharmonic fall-off; the mean is AUGMENTED's on face_A and
    BASE's, moved by BASE's modes' prediction from the face, elsewhere (augment.combine).
    """
    from ..augment import combine as comb
    from ..errors import InputError
    from ..model import package

    aug = package.load(augmented)
    base = package.load(base_dir)
    try:
        new = comb.combine(base, aug, max_modes=max_modes)
    except ValueError as e:
        raise InputError(augmented, str(e)) from None
    extra = {p.name: p.read_bytes() for p in Path(augmented).iterdir()
             if p.is_file() and p.suffix in ("", ".txt", ".json") and p.name != "model.json"}
    path = package.save(new, out, extra)
    c = new.manifest["combined"]
    click.echo(f"wrote {path}: {c['base_modes']} base modes + {c['residual_modes']} augmented face directions "
               f"(of {c['augmented_modes']})")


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

@model.command("train-refine")
@click.argument("population", type=click.Path(path_type=Path))
@click.option("--bases", "bases_dir", type=click.Path(path_type=Path), default=Path("models/texture"), show_default=True,
              help="Regional pyramid bases (hifihead model build-texture-bases): regions, resolutions and the fit.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Networks folder to write, e.g. models/refine.")
@click.option("--budget-s", type=float, default=600.0, show_default=True, help="Wall-clock training budget (seconds).")
@click.option("--steps", type=int, default=None, help="Stop after this many steps (a reproducible length; the budget still caps).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of augmentation, patches and weights.")
@click.option("--patch", type=int, default=96, show_default=True, help="Training patch size (texels, multiple of 32).")
@click.option("--batch", type=int, default=6, show_default=True, help="Patches per step.")
@click.option("--threads", type=int, default=1, show_default=True,
              help="Torch CPU threads (1: on a shared 2-core machine a second thread mostly waits).")
@click.option("--calibration-heads", type=click.IntRange(0, None), default=48, show_default=True,
              help="Training heads (the population's, then augmented ones) the per-region band-energy "
                   "calibration is learnt from (0: none; refine-maps then keeps the networks' detail as it is).")
@click.option("--quiet", is_flag=True, help="No per-step loss lines.")
def train_refine(population: Path, bases_dir: Path, out: Path, budget_s: float, steps: int | None, seed: int,
                 patch: int, batch: int, threads: int, calibration_heads: int, quiet: bool) -> None:
    """Train refine-maps' albedo and normal networks on POPULATION into OUT.

    POPULATION: a head dataset (hifihead synth heads) with albedo.exr and normal.exr at least
    at the bases' high resolution; best a population the bases were NOT built from, so that
    the regional fit of its heads is as imperfect as on a new capture. Each training head is
    augmented (regions of other heads swapped in, Reinhard colour transfer), fitted with
    regional-fit's regional fit, and cut into face patches (see docs/refine.md).

    After the networks, a per-region calibration of the refined albedo's pore / hair band
    energy is learnt from --calibration-heads fitted training heads (docs/refine.md).

    OUT gets refine.json (schema data_schema/refine-networks.v2.schema.json: networks, file
    checksums, training record and loss history, calibration), albedo_net.npz, normal_net.npz
    (the generators' weights),
    face_mask.png, regions.png (the bases' regions, for the calibration) and loss_curve.png.
    """
    import numpy as np

    from ..refine import calibrate, curve, package, train, training_data
    from ..texture import bases as texture_bases

    if patch < 32 or patch % 32:
        raise click.BadParameter("must be a positive multiple of 32", param_hint="--patch")
    if budget_s <= 0 or batch < 1:
        raise click.BadParameter("budget and batch must be positive", param_hint="--budget-s/--batch")
    bases = texture_bases.load(bases_dir)
    data = training_data.from_bases(population, bases)
    settings = train.settings_for(bases.hi, budget_s=budget_s, max_steps=steps, seed=seed, patch=patch, batch=batch,
                                  threads=threads)
    report = (lambda row: None) if quiet else (
        lambda row: click.echo(f"step {row['step']} {row['seconds']:.0f}s heads {row['heads']} "
                               f"albedo L1 {row['albedo_l1']:.4f} normal L1 {row['normal_l1']:.4f}", err=True))
    result = train.train(data.store, data.regions, data.face, data.degrade, settings, report)
    manifest = {
        "source": {"population": str(population), "n_heads": len(data.store), "bases": str(bases_dir),
                   "bases_source": bases.manifest.get("source"), "regions": data.region_names},
        "training": {"settings": settings.to_dict(), "steps": result.steps, "heads_seen": result.heads_seen,
                     "seconds": round(result.seconds, 1), "data_seconds": round(result.data_seconds, 1),
                     "history": result.history},
    }
    png = curve.loss_curve_png(result.history) if result.history else None
    labels = np.asarray(bases.labels_hi)
    cal = None
    if calibration_heads:
        t = time.perf_counter()
        cal = calibrate.learn(data.store, data.regions, data.face, data.degrade, labels, calibration_heads,
                              np.random.default_rng(seed + 1), settings.augment)
        manifest["training"]["calibration_seconds"] = round(time.perf_counter() - t, 1)
    path = package.save(out, result.albedo.to_arrays(), result.normal.to_arrays(), data.face, manifest, png, labels, cal)
    click.echo(f"wrote {path}: {result.steps} steps on {result.heads_seen} augmented heads in {result.seconds:.0f} s"
               + (f", calibration from {calibration_heads} heads" if cal is not None else ""))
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
