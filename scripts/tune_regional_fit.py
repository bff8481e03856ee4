#!/usr/bin/env python
"""Sweep regional-fit's settings on heads an eval_texture.py run has fitted (tuning heads only).

    .venv/bin/python scripts/tune_regional_fit.py --eval results/tune4000 [--work results/tune4000/work]
        [--low-sigma 0 0.02 0.04] [--ridge 0.1] [--seam-sigma 0 2 4] [--mode view blend] [--global-lips 0 0.75]

Per head (OUT/<head>/optimize, WORK/<head>/views, WORK/population/subjects/NNNN) the de-lit
unwrap is made once per low-band setting (``--mode view``: each view's map takes its low band
from optimize's global albedo before blending; ``blend``: the blended map does), then fitted
and synthesised for every ridge and seam sigma, and scored as eval_texture.py does (face PSNR
after one per-channel gain; per region with a gain per region). Prints one row per setting:
the mean face PSNR, the mean per-region PSNRs and the worst region's margin over the global
albedo. Use seeds the evaluation does not use (eval_texture.py --seed 4000).
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from eval_texture import up  # noqa: E402

from hifihead import artefacts  # noqa: E402
from hifihead.color import srgb_encode  # noqa: E402
from hifihead.score import texture as score_texture  # noqa: E402
from hifihead.model import package  # noqa: E402
from hifihead.texture import bases as tb  # noqa: E402
from hifihead.texture import delight, pipeline, regional, regions  # noqa: E402


def psnrs(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray, labels: np.ndarray) -> dict:
    """{"face" | region: {"psnr_db"}}: eval_texture.py's PSNRs (sRGB, one per-channel gain over
    the face, one per region), without its slower SSIM and CIEDE2000."""
    out = {}
    for name, m in [("face", mask)] + [(r, mask & (labels == k)) for k, r in enumerate(regions.NAMES)]:
        if m.sum() < 50:
            continue
        p = np.clip(pred[m] * score_texture.gain_match(pred, truth, m), 0, 1)
        mse = float(((srgb_encode(p) - srgb_encode(truth[m])) ** 2).mean())
        out[name] = {"psnr_db": float(10 * np.log10(1.0 / max(mse, 1e-30)))}
    return out


def head_settings(o: Path, w: Path, subject: Path, bases, model, a) -> dict:
    import cv2

    opt = artefacts.read_json(o / "optimize" / "optimize.json", pipeline.OPTIMIZE_FORMAT)
    views = artefacts.read_json(w / "views" / "views.json", pipeline.VIEWS_FORMAT)
    V = np.asarray(artefacts.read_ply(o / "optimize" / "mesh.ply")["vertices"], np.float64)
    ref = pipeline.global_albedo(o / "optimize", opt, bases.lo)
    size = bases.hi
    truth = up(artefacts.read_exr(subject / "albedo.exr"), size)
    plain = delight.delit_unwrap(w / "views", views, opt, model, V, bases.lo)
    mask = (cv2.resize(plain.weight, (size, size), interpolation=cv2.INTER_NEAREST) > 0) & (bases.labels_hi != regions.OUTSIDE)
    glob = up(artefacts.read_exr(o / "optimize" / "albedo.exr"), size)
    out = {"global": psnrs(glob, truth, mask, bases.labels_hi)}
    for mode, ls in itertools.product(a.mode, a.low_sigma):
        if ls == 0 and mode != a.mode[0]:
            continue
        if ls == 0:
            tex = plain
        elif mode == "view":
            tex = delight.delit_unwrap(w / "views", views, opt, model, V, bases.lo, reference=ref, low_sigma=ls)
        else:
            tex = delight.DelitTexture(delight.low_band_match(plain.albedo, plain.covered, ref, ls * bases.lo),
                                       plain.weight, plain.covered)
        for ridge, lam in itertools.product(a.ridge, a.prior):
            target, weight = tex.albedo, tex.weight
            if lam > 0:
                target, weight = regional.with_prior(bases, tex.albedo, tex.weight, ref,
                                                     {r: lam for r in a.prior_regions})
            coeffs = regional.fit_coefficients(bases, target, weight, ridge=ridge,
                                               region_ridge={r: ridge * a.region_ridge for r in a.prior_regions})
            raw, _ = regional.synthesize(bases, coeffs, feather=0.0)
            for seam, g in itertools.product(a.seam_sigma, a.global_lips):
                pred = raw if seam == 0 else raw + regional.residual_correction(bases, coeffs, tex.albedo, tex.weight,
                                                                                 sigma=seam)
                mix = (lambda x: x) if g == 0 else (lambda x: regional.blend_global(bases, x, glob, {"lips": g}))
                out[(mode if ls else "-", ls, ridge, lam, seam, 0, g)] = psnrs(mix(pred), truth, mask, bases.labels_hi)
                for f in a.feather:
                    fp = pred + regional.feather_borders(bases, coeffs, sigma=f)
                    out[(mode if ls else "-", ls, ridge, lam, seam, f, g)] = psnrs(mix(fp), truth, mask, bases.labels_hi)
        if a.delit:
            out[(mode if ls else "-", ls, "delit", 0, 0, 0, 0)] = psnrs(up(tex.albedo, size), truth, mask,
                                                                        bases.labels_hi)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--eval", type=Path, required=True, help="eval_texture.py --out of the tuning heads")
    ap.add_argument("--work", type=Path, default=None, help="its --work (default EVAL/work)")
    ap.add_argument("--bases", type=Path, default=Path("models/texture"))
    ap.add_argument("--model", type=Path, default=Path("models/ict"))
    ap.add_argument("--low-sigma", type=float, nargs="+", default=[0.0, 0.02, 0.04])
    ap.add_argument("--mode", nargs="+", default=["view"], choices=["view", "blend"])
    ap.add_argument("--ridge", type=float, nargs="+", default=[regional.RIDGE])
    ap.add_argument("--prior", type=float, nargs="+", default=[0.0],
                    help="weights of optimize's global albedo as a second observation (regional.with_prior)")
    ap.add_argument("--region-ridge", type=float, default=1.0, help="ridge factor of the --prior-regions")
    ap.add_argument("--prior-regions", nargs="+", default=["lips"], choices=list(regions.NAMES))
    ap.add_argument("--seam-sigma", type=float, nargs="+", default=[0.0])
    ap.add_argument("--feather", type=float, nargs="*", default=[], help="also with feather_borders of these sigmas (fractions of the tile)")
    ap.add_argument("--global-lips", type=float, nargs="+", default=[0.0],
                    help="shares of optimize's global albedo blended into the lips (regional.blend_global)")
    ap.add_argument("--delit", action="store_true", help="also score the de-lit maps themselves")
    a = ap.parse_args()
    work = a.work or a.eval / "work"
    bases, model = tb.load(a.bases), package.load(a.model)
    heads = sorted(p.name for p in a.eval.iterdir() if (p / "optimize" / "optimize.json").exists())
    per = {}
    with pipeline.single_threaded():
        for h in heads:
            index = int(h.split("-")[-1])
            per[h] = head_settings(a.eval / h, work / h, work / "population" / "subjects" / f"{index:04d}", bases,
                                   model, a)
            print(f"{h}: " + ", ".join(f"{k}: {v['face']['psnr_db']:.2f}" for k, v in per[h].items()), flush=True)
    names = ["face", *regions.NAMES]
    mean = {k: {r: float(np.mean([per[h][k][r]["psnr_db"] for h in heads])) for r in names} for k in per[heads[0]]}
    print(f"\n{len(heads)} heads ({', '.join(heads)}); PSNR dB, mean over heads; margin = worst region minus global's")
    print("| mode | low sigma | ridge | prior | seam sigma | feather | global lips | " + " | ".join(names) + " | margin |")
    print("|---|---|---|---|---|---|---|" + "---|" * (len(names) + 1))
    for k, m in mean.items():
        key = ("global", "-", "-", "-", "-", "-", "-") if k == "global" else k
        margin = min(m[r] - mean["global"][r] for r in names)
        print("| " + " | ".join(map(str, key)) + " | " + " | ".join(f"{m[r]:.2f}" for r in names) + f" | {margin:+.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
