"""``hifihead optimize``: multiview RGB-D optimisation of the morphable model (paper Sec. 4.3).

Inputs: a select-frames folder (views.json) and a fit-init folder (fit-init.json: the
starting identity, albedo coefficients and per-view poses). Output folder (written
atomically)::

    DIR/
      optimize.json       schema data_schema/optimize.v1.schema.json (format hifihead.optimize/1):
                          settings used, identity and albedo coefficients, per-view 4x4 row-major
                          model -> upright camera poses and 27 SH values, the reference (front)
                          frame, final losses, SFace cosine input-vs-render (init and final),
                          timings, notes (e.g. views requested but missing)
      mesh.ply            the fitted neutral face, model coordinates, metres (the basis shape
                          plus identity_offset.npy, the vertex refinement's (N, 3) offset)
      mesh_front.ply      the same in the front view's upright camera frame (for 'hifihead score
                          geometry'; sidecar mesh_front.json names the frame)
      albedo.exr/.png     the fitted albedo of UV tile 0 (linear RGB; PNG sRGB preview); without
                          an albedo model, fit-init's blended texture (held fixed)
      renders/<group>.png the fitted model rendered into each view's 300x300 face crop
      overlays/<group>.png render blended over the crop; green = detected landmarks, red = model
      losses.json/.png    every loss term per iteration (unweighted) and the weighted total

Settings: the code's defaults (hifihead/fitting/settings.py), then the ``optimize:`` section
of --config, then each --set KEY=VALUE (dotted keys, YAML values), e.g.
``--set weights.identity=0 --set views=front --set iterations=50``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click


@click.command("optimize")
@click.argument("views", type=click.Path(path_type=Path))
@click.argument("init", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Folder to write (replaced if present).")
@click.option("--model", "model_dir", type=click.Path(path_type=Path), default=Path("models/ict"), show_default=True,
              help="Morphable-model package (the ICT import, or the augmented basis from build-3dmm).")
@click.option("--albedo", "albedo_dir", type=click.Path(path_type=Path), default=None,
              help="Albedo model package ('hifihead model build-albedo'); without it the albedo is fit-init's "
                   "texture, held fixed.")
@click.option("--config", "config_file", type=click.Path(path_type=Path), default=None,
              help="YAML file whose 'optimize:' section overrides the defaults.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override one setting (dotted key, YAML value); repeatable.")
@click.option("--vertex-refine/--no-vertex-refine", "vertex_refine", default=None,
              help="Per-vertex refinement of the face toward the fused depth after the basis fit "
                   "[default: the setting vertex_refine.enabled, on].")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=None,
              help="Where it runs (= a last --set device=...): auto = CUDA when torch sees a GPU, else CPU. "
                   "Default: the settings' (auto).")
@click.option("--quiet", is_flag=True, help="No per-iteration progress on stderr.")
def optimize(views: Path, init: Path, out: Path, model_dir: Path, albedo_dir: Path | None, config_file: Path | None,
             overrides: tuple[str, ...], vertex_refine: bool | None, device: str | None, quiet: bool) -> None:
    """Fit identity, albedo, per-view lighting and poses to the views in VIEWS (a select-frames
    folder), starting from INIT (a fit-init folder): the paper's RGB, depth, identity and
    landmark losses with shape/albedo regularisation, rendered by a differentiable deferred
    renderer (CPU; CUDA when available). Geometry first: a robust Gauss-Newton fit of the
    identity and every view's pose to the views' fused depth; then albedo and per-view
    light solved on that geometry (alternating IRLS) and polished by 20 Adam steps with every
    loss term (--set geometry_first.enabled=false: the joint Adam loop of `iterations` steps,
    lr 0.05 x 0.9 every 10, then the Gauss-Newton refinement; --set refine.iterations=0
    switches the Gauss-Newton step off); last, a regularised per-vertex refinement of the face
    toward that depth beyond the basis (--no-vertex-refine switches it off). The Gauss-Newton
    and the vertex refinement run in a second process beside torch's import and the appearance
    fit (the same results; --set geometry_first.worker=false keeps one process).

    Settings: the defaults (hifihead/fitting/settings.py), then the 'optimize:' section of
    --config, then each --set (e.g. --set weights.identity=0 --set views=front --set
    iterations=50). Output folder DIR (written atomically):

    \b
      optimize.json        settings, identity/albedo coefficients, per-view 4x4 poses
                           (model -> upright camera, row-major) and 27 SH values, the
                           reference frame, final losses, SFace cosine input vs render,
                           refinement diagnostics, quality measures without ground
                           truth (inner-landmark error vs fit-init's, coefficient
                           size in sd, per-view depth noise and its MAP weight),
                           timings, notes (schema
                           data_schema/optimize.v1.schema.json)
      mesh.ply             fitted neutral face, model coordinates, metres (basis shape
                           + identity_offset)
      identity_offset.npy  (N, 3) float32 per-vertex offset of the vertex refinement
                           (model coordinates, metres; absent when it is off)
      mesh_front.ply/.json the same in the front view's upright camera (score geometry)
      albedo.exr/.png      fitted albedo of UV tile 0 (linear; PNG sRGB)
      renders/GROUP.png    the fit rendered into each view's face crop
      overlays/GROUP.png   render over the crop; green detected, red model landmarks
      losses.json/.png     every loss term per iteration and the weighted total
    """
    import yaml

    from .. import devices
    from ..errors import InputError
    from ..fitting import geometry_worker
    from ..fitting import settings as S
    from ..malloc import keep_large_blocks

    keep_large_blocks()             # its large temporaries: no page faults each iteration

    cfg = {}
    if config_file is not None:
        try:
            doc = yaml.safe_load(config_file.read_text()) or {}
        except FileNotFoundError:
            raise InputError(config_file, "file not found") from None
        except yaml.YAMLError as e:
            raise InputError(config_file, f"not valid YAML ({e})") from None
        if not isinstance(doc, dict):
            raise InputError(config_file, "expected a mapping")
        cfg = dict(doc.get("optimize") or {})
        cfg.pop("model", None)     # the workflow's choice of basis; here that is --model
    try:
        sets = S.parse_overrides(list(overrides) + ([f"device={device}"] if device else []))
        if vertex_refine is not None:
            sets.setdefault("vertex_refine", {})["enabled"] = vertex_refine
        settings = S.make(cfg, sets)
    except ValueError as e:
        raise click.BadParameter(str(e), param_hint="--config/--set") from None

    def progress(it, history):
        if not quiet and (it % 10 == 0):
            parts = ", ".join(f"{k} {history[k][-1]:.4g}" for k in ("total", "depth", "rgb", "landmarks", "identity")
                              if history[k] and history[k][-1] == history[k][-1])
            print(f"iteration {it}: {parts}", file=sys.stderr, flush=True)

    try:
        devices.precheck(settings.device)      # before any input is read, as torch's check would be
    except ValueError as e:
        raise InputError(Path("settings: device"), str(e)) from None
    # the geometry's second process starts first (it imports Open3D while this one reads the
    # inputs), and this one imports torch (~2 s) only once it has sent them
    worker = geometry_worker.GeometryWorker(model_dir, settings) if geometry_worker.worth_starting(settings) else None
    try:
        prepared = geometry_worker.prepare(views, init, model_dir, settings)
        if worker is not None:
            worker.start(views, *prepared)
        from ..fitting import optimize as opt
    except BaseException:
        if worker is not None:
            worker.close()
        raise

    doc = opt.run(views, init, out, model_dir, albedo_dir, settings, progress=progress, worker=worker,
                  prepared=prepared)
    fl = doc["final_losses"]
    cos = doc["identity_cosine"]
    cos_s = "n/a" if cos["final"] is None else f"{cos['init']:.3f} -> {cos['final']:.3f}"
    unit = "mm" if settings.depth_norm == "l1" else "mm^2"
    depth = "n/a" if fl.get("depth") is None else f"{fl['depth']:.3g} {unit}"
    click.echo(f"wrote {out / 'optimize.json'}: {len(doc['views_used'])} views, depth loss {depth}, "
               f"identity cosine {cos_s}; {doc['timings']['total_s']:.1f} s")
    q = doc["quality"]
    lf, li = q["landmarks_inner"]["final"], q["landmarks_inner"]["fit_init"]
    if lf["px"] is not None:
        click.echo(f"quality: inner landmarks {lf['px']:.2f} px ({lf['iod_pct']:.2f} % of the eye distance; fit-init "
                   f"{li['px']:.2f} px, {li['iod_pct']:.2f} %), identity |c| {q['identity']['norm_sd']:.2f} sd, max "
                   f"{q['identity']['max_abs_sd']:.2f} sd; depth sigma "
                   + ", ".join(f"{d['group']} {d['sigma_mm']:.2f} mm (weight {d['depth_weight']:.2f})" for d in q["depth"]))
    for n in doc.get("notes", []):
        click.echo(f"note: {n}", err=True)
