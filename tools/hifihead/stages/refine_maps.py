"""``hifihead refine-maps``: detail synthesis on the regional fit's albedo and normal maps."""

from __future__ import annotations

import time
from pathlib import Path

import click
import numpy as np


@click.command("refine-maps")
@click.argument("regional", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Folder to write, e.g. results/demo/refine-maps.")
@click.option("--networks", "networks_dir", type=click.Path(path_type=Path), default=Path("models/refine"),
              show_default=True, help="Networks folder from 'hifihead model train-refine'.")
@click.option("--tile", type=int, default=544, show_default=True, help="Inference tile size (texels).")
@click.option("--overlap", type=int, default=32, show_default=True, help="Texels shared by neighbouring tiles.")
@click.option("--threads", type=int, default=2, show_default=True, help="CPU threads (BLAS on the CPU, torch's on a GPU).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True,
              help="Where the networks run: auto = CUDA when torch sees a GPU, else the CPU (numpy, without torch).")
@click.option("--normals", type=click.Choice(["network", "fit"]), default="fit", show_default=True,
              help="Normal map: the regional fit's passed through, or the normal network's (which makes the "
                   "fit's smoothed map worse: +0.005 deg on the tuning heads, docs/refine.md).")
def refine_maps(regional: Path, out: Path, networks_dir: Path, tile: int, overlap: int, threads: int,
                device: str, normals: str) -> None:
    """Refine the regional fit's maps in REGIONAL (a regional-fit folder) into OUT.

    The albedo network adds detail (pores, brow hairs) to the fitted albedo; the normal map is
    the fit's (``--normals network``: the normal network on the refined albedo and the fitted
    normal map). Inference runs in
    overlapping, cross-faded tiles over the face; texels off the face pass through.

    OUT gets refine-maps.json (schema data_schema/refine-maps.v1.schema.json), albedo.exr
    (linear RGB, half) and albedo.png (sRGB), normal.exr (unit tangent-space normals, x = +u,
    y = +v, z = out; half) and normal.png ((n + 1) / 2), at the regional fit's resolution.
    """
    from .. import artefacts
    from ..color import srgb_encode_8bit
    from ..devices import resolve
    from ..errors import InputError
    from ..refine import infer, inputs, package

    if tile < 32 or not 0 <= overlap < tile // 2:
        raise click.BadParameter("need tile >= 32 and 0 <= overlap < tile / 2", param_hint="--tile/--overlap")
    try:
        dev = resolve(device)
    except ValueError as e:
        raise click.BadParameter(str(e), param_hint="--device") from None
    t0 = time.perf_counter()
    fitted = inputs.read_regional(regional)
    nets = package.load(networks_dir)
    if fitted.resolution != nets.resolution:
        raise InputError(fitted.albedo_path, f"maps are {fitted.resolution} px but the networks in {networks_dir} "
                                             f"were trained at {nets.resolution} px")
    t1 = time.perf_counter()
    albedo, normal, stats = infer.refine(nets, fitted.albedo, fitted.normal,
                                         infer.TileSettings(tile=tile, overlap=overlap, threads=threads,
                                                            device=dev), normals=normals)
    t2 = time.perf_counter()
    with artefacts.atomic_dir(out) as tmp:
        artefacts.write_exr(tmp / "albedo.exr", albedo, half=True)
        artefacts.write_image(tmp / "albedo.png", srgb_encode_8bit(albedo))
        artefacts.write_exr(tmp / "normal.exr", normal, half=True)
        artefacts.write_image(tmp / "normal.png", np.round(np.clip((normal + 1) / 2, 0, 1) * 255).astype(np.uint8))
        doc = {"resolution": fitted.resolution, "uv_tile": 0,
               "inputs": {"regional": str(regional), "albedo": str(fitted.albedo_path), "normal": str(fitted.normal_path),
                          "networks": str(networks_dir), "networks_sha256": nets.manifest["sha256"]},
               "files": {"albedo": "albedo.exr", "albedo_png": "albedo.png", "normal": "normal.exr",
                         "normal_png": "normal.png"},
               "normal_convention": "tangent space: x = +u tangent, y = +v bitangent (OpenGL Y+), z = surface normal",
               "tiles": stats["tiles"], "device": dev, "normals": normals,
               "timings": {"read_s": round(t1 - t0, 3), **{f"{k}_s": v for k, v in stats["seconds"].items()},
                           "write_s": round(time.perf_counter() - t2, 3)}}
        artefacts.write_json(tmp / "refine-maps.json", doc, "hifihead.refine-maps/1")
    click.echo(f"wrote {out}: {fitted.resolution} px, albedo {stats['seconds']['albedo']:.1f} s, "
               f"normal {stats['seconds']['normal']:.1f} s ({stats['tiles']['albedo']} tiles)")
