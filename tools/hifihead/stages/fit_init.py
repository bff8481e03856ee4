"""``hifihead fit-init``: the initial model fit (shape, poses, texture, albedo) of selected views.

Input: the output folder of ``hifihead select-frames`` (views.json, schema
data_schema/views.v1.schema.json). Output folder (written atomically)::

    DIR/
      fit-init.json      schema data_schema/fit-init.v1.schema.json (format hifihead.fit-init/1):
                         identity coefficients, per-view model->camera poses (4x4 row-major,
                         metres, upright camera frames), landmark residuals, albedo
                         coefficients, texture coverage, timings
      mesh.ply           the initial shape, model coordinates, metres
      mesh_front.ply     the same in the front view's upright camera frame (for 'hifihead score
                         geometry'; sidecar mesh_front.json names the frame)
      texture.exr/.png   the blended UV texture of tile 0 (linear RGB; PNG sRGB preview);
                         unseen texels come from the fitted albedo (or the nearest seen texel)
      coverage.png       texels seen by some view
      masks/<group>.png  the per-view blend masks in UV
      partial/<group>.png the per-view partial textures (preview)
      albedo_init.exr/.png the albedo model fitted to the blend (with --albedo)
"""

from __future__ import annotations

from pathlib import Path

import click


@click.command("fit-init")
@click.argument("views", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Folder to write (replaced if present).")
@click.option("--model", "model_dir", type=click.Path(path_type=Path), default=Path("models/ict"), show_default=True,
              help="Morphable-model package.")
@click.option("--albedo", "albedo_dir", type=click.Path(path_type=Path), default=None,
              help="Albedo model package ('hifihead model build-albedo'); without it no albedo fit.")
@click.option("--resolution", type=int, default=512, show_default=True,
              help="UV texture size (the albedo model's size when --albedo is given).")
@click.option("--components", type=int, default=None, help="Identity modes to fit [default: all].")
@click.option("--shape-reg", type=float, default=1.0, show_default=True,
              help="Ridge weight of the identity prior (1 = MAP with 3 mm landmark noise, about the "
                   "spread of the MediaPipe-to-model table).")
@click.option("--albedo-reg", type=float, default=1.0, show_default=True,
              help="Ridge weight of the albedo prior (1 = MAP with 0.05 texel noise).")
@click.option("--workers", type=int, default=2, show_default=True,
              help="Processes that unwrap the views (1: this one alone; the files are the same).")
def fit_init(views: Path, out: Path, model_dir: Path, albedo_dir: Path | None, resolution: int,
             components: int | None, shape_reg: float, albedo_reg: float, workers: int) -> None:
    """Fit the morphable model to the views selected in VIEWS (a select-frames folder).

    Shape: ridge regression of the identity coefficients to the views' depth-lifted 3D
    landmarks, alternating with the per-view rigid poses; eyes, nose and mouth weigh more and
    the jaw contour slides along the model's jaw line. Texture: each view unwrapped into UV,
    blended with landmark-derived masks by Laplacian pyramid blending; albedo coefficients by
    ridge regression to the blend. Output folder DIR (written atomically):

    \b
      fit-init.json        identity coefficients, per-view 4x4 poses (model -> upright camera,
                           row-major), landmark residuals, albedo coefficients, coverage,
                           timings (schema data_schema/fit-init.v1.schema.json)
      mesh.ply             initial shape, model coordinates, metres
      mesh_front.ply/.json the same in the front view's upright camera (score geometry)
      texture.exr/.png     blended UV texture of tile 0 (linear; PNG sRGB)
      coverage.png         texels seen by some view
      masks/GROUP.png      per-view blend masks in UV
      partial/GROUP.png    per-view partial textures
      albedo_init.exr/.png albedo model fitted to the blend (with --albedo)
    """
    from ..fitting import init_pipeline

    if resolution < 16:
        raise click.BadParameter("must be at least 16", param_hint="--resolution")
    if workers < 1:
        raise click.BadParameter("must be at least 1", param_hint="--workers")
    doc = init_pipeline.run(views, out, model_dir, albedo_dir, resolution=resolution, n_components=components,
                            shape_reg=shape_reg, albedo_reg=albedo_reg, workers=workers)
    rms = ", ".join(f"{p['group']} {p['rms_mm']:.1f}" for p in doc["poses"])
    click.echo(f"wrote {out / 'fit-init.json'}: landmark RMS mm {rms}; texture coverage "
               f"{100 * doc['texture']['coverage']:.0f}%; {doc['timings']['total_s']:.2f} s")
