"""``hifihead regional-fit``: 2K albedo and normal maps from the views and optimize's fit.

The paper's regional fitting (Sec. "Facial Reflectance Synthesis"): each view's texture is
extracted with optimize's shape and poses, de-lit with its per-view SH lighting, unwrapped
and Laplacian-pyramid blended into a low-resolution albedo; the regional pyramid bases
(``hifihead model build-texture-bases``) are fitted to it (l2 + total variation + ridge) and
the same coefficients give the high-resolution albedo and normal map. Output folder
(written atomically)::

    DIR/
      regional-fit.json      schema data_schema/regional-fit.v1.schema.json (format
                             hifihead.regional-fit/1): resolutions, files, per-region
                             coefficient counts and coverage, per-view texel counts, timings
      albedo_2048.exr/.png   fitted albedo of UV tile 0 (linear half EXR / sRGB PNG)
      normal_2048.exr/.png   tangent-space normals (x = +u, y = +v "Y+", z = normal; PNG (n+1)/2)
      delit_512.exr/.png     the de-lit blended albedo the fit starts from (0 where unseen)
      weight_512.png         the fit's per-texel weight
      coefficients.npz       per-region coefficients

The "_2048" / "_512" names stay when the bases use other resolutions (the JSON has them).
"""

from __future__ import annotations

from pathlib import Path

import click


@click.command("regional-fit")
@click.argument("views", type=click.Path(path_type=Path))
@click.argument("optimize", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Folder to write (replaced if present).")
@click.option("--bases", "bases_dir", type=click.Path(path_type=Path), default=Path("models/texture"),
              show_default=True, help="Texture-bases package (hifihead model build-texture-bases).")
@click.option("--model", "model_dir", type=click.Path(path_type=Path), default=Path("models/ict"), show_default=True,
              help="Model package of optimize's mesh.")
@click.option("--hi", type=int, default=None, help="Required output resolution: bases of another one are an error.")
@click.option("--w-tv", type=float, default=1e-4, show_default=True, help="Weight of the total-variation term.")
@click.option("--ridge", type=float, default=0.1, show_default=True,
              help="Weight of the coefficient prior (the paper's 1e-3 overfits the de-lit map's errors).")
@click.option("--seam-sigma", type=float, default=0.0, show_default=True,
              help="Add the per-region smooth residual of the fit (this sigma, lo texels; 0 = off): "
                   "hides region seams but copies the de-lit map's errors.")
@click.option("--low-sigma", type=float, default=None,
              help="Scale (Gaussian sigma, fraction of the UV tile) below which each view's de-lit map takes "
                   "its colour from optimize's global albedo; 0 = off.  [default: the library's]")
@click.option("--feather", type=float, default=None,
              help="Width (Gaussian sigma, fraction of the UV tile) of the ramps that replace colour steps at region borders; "
                   "0 = off.  [default: the library's]")
@click.option("--global-lips", type=float, default=None,
              help="Share (0-1) of optimize's global albedo blended into the lips, where the de-lit unwrap is "
                   "poorest; 0 = the regional fit alone.  [default: the library's]")
@click.option("--capture-detail", type=float, default=1.0, show_default=True,
              help="Scale of the per-region gains with which the band the views resolve below the fit's texel "
                   "(a de-lit unwrap at 512 px) replaces the fit's own band there; 0 = off.")
@click.option("--fine-band", type=float, default=1.0, show_default=True,
              help="Share of the fit's detail finer than that band kept (other heads' detail: 0 = drop it).")
@click.option("--normal-sigma", type=float, default=None,
              help="Gaussian sigma (fraction of the UV tile) of the normal map's smoothing; 0 = the bases' "
                   "synthesis as it is.  [default: the library's]")
def regional_fit(views: Path, optimize: Path, out: Path, bases_dir: Path, model_dir: Path, hi: int | None,
                 w_tv: float, ridge: float, seam_sigma: float, low_sigma: float | None, feather: float | None,
                 global_lips: float | None, capture_detail: float, fine_band: float, normal_sigma: float | None) -> None:
    """Fit the regional texture bases to the de-lit VIEWS (select-frames) using OPTIMIZE's
    shape, poses and lighting; write the hi-resolution albedo and normal maps into OUT.

    \b
    OUT/regional-fit.json     schema data_schema/regional-fit.v1.schema.json
    OUT/albedo_2048.exr/.png  albedo, UV tile 0 (linear half EXR / sRGB PNG)
    OUT/normal_2048.exr/.png  tangent-space normals (x = +u, y = +v "Y+"; PNG (n+1)/2)
    OUT/delit_512.exr/.png    the de-lit blended albedo the fit starts from
    OUT/weight_512.png        the fit's per-texel weight
    OUT/coefficients.npz      per-region coefficients

    The names keep "_2048" / "_512" whatever the bases' resolutions (the JSON has them).
    """
    from ..texture import delight, detail, pipeline, regional

    if capture_detail < 0 or not 0 <= fine_band <= 1 or (normal_sigma is not None and normal_sigma < 0):
        raise click.BadParameter("need --capture-detail >= 0, 0 <= --fine-band <= 1, --normal-sigma >= 0")

    doc = pipeline.run(views, optimize, out, bases_dir, model_dir, hi=hi, w_tv=w_tv, ridge=ridge, seam_sigma=seam_sigma,
                       low_sigma=delight.LOW_SIGMA if low_sigma is None else low_sigma,
                       feather=regional.FEATHER_SIGMA if feather is None else feather,
                       global_lips=regional.GLOBAL_SHARE["lips"] if global_lips is None else global_lips,
                       capture_detail=capture_detail, fine_band=fine_band,
                       normal_sigma=detail.NORMAL_SIGMA if normal_sigma is None else normal_sigma)
    click.echo(f"wrote {out}: {doc['resolution']['hi']} px albedo + normal, coverage {doc['coverage']:.2f}, "
               f"{doc['timings']['total_s']:.2f} s")
