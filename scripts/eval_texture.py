#!/usr/bin/env python
"""The reflectance evaluation of issue 11 ("Acceptance"): simulated captures -> optimize ->
regional-fit (-> refine-maps) -> albedo / normal / detail scores against the true maps.

    .venv/bin/python scripts/eval_texture.py [--heads 3] [--seed 4000] [--bases models/texture]

Held-out population heads (seed 4000 + i: apart from every population the models are built
from, demo 7, albedo 1, build-3dmm 0, texture 3, and the fitting evaluation's 1000) at the
bases' hi resolution are each captured by the simulator (`hifihead synth capture`), then
ingest -> select-frames -> fit-init -> optimize -> regional-fit run with the workflow's
models (steps and their skip-when-fresh logic are scripts/eval_fitting.py's). Rows, all on
the same heads and the same mask (the face texels some view saw, i.e. regional-fit's weight
> 0, in the bases' face charts), scored per region (the bases' 8 regions) and overall:

    global        optimize's albedo.exr (the global PCA albedo, 512 px, upsampled)
    delit-lo      regional-fit's de-lit blended unwrap (delit_512.exr, lo, upsampled)
    regional-raw  the regional bases' synthesis alone (the paper's), without the residual correction
    regional      regional-fit's albedo_2048.exr (the stage's output)
    refined       refine-maps' albedo.exr, when OUT/<head>/refine-maps exists

Albedo: PSNR / SSIM / CIEDE2000 after per-channel gain normalisation (hifihead.score.texture).
Normals (regional, refined, and a flat map as the baseline): mean angular error over the mask.
Detail: a difference-of-Gaussians band of the sRGB luminance (sigma 0.5 and 1.5 texels at
1024 px, scaled with the resolution: pores, brow hairs, stubble) -> ratio of the prediction's
band energy to the truth's (1.0 = as much detail as the truth) and the band's PSNR, over the
mask eroded by the band's support.
Writes OUT/summary.json and OUT/table.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from eval_fitting import Runner, nice, prepare  # noqa: E402

from hifihead import artefacts  # noqa: E402
from hifihead.color import luminance, srgb_encode  # noqa: E402
from hifihead.score import texture as score_texture  # noqa: E402
from hifihead.texture import bases as tb  # noqa: E402
from hifihead.texture import regional, regions  # noqa: E402

ROWS = ("global", "delit-lo", "regional-raw", "regional", "refined")
STEPS = ("capture", "ingest", "views", "fit-init", "optimize", "regional-fit", "score")


def up(img: np.ndarray, size: int) -> np.ndarray:
    return score_texture.fit_to(np.asarray(img, np.float32)[..., :3], (size, size))


def band(linear: np.ndarray, size: int) -> np.ndarray:
    """Difference-of-Gaussians band (H, W) of the sRGB luminance at pore / hair scale."""
    y = luminance(srgb_encode(np.clip(linear, 0, 1))).astype(np.float32)
    s = size / 1024
    return cv2.GaussianBlur(y, (0, 0), 0.5 * s) - cv2.GaussianBlur(y, (0, 0), 1.5 * s)


def albedo_metrics(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray, labels: np.ndarray, size: int) -> dict:
    """Face: hifihead.score.texture's full report; regions: the same PSNR and CIEDE2000 (gain
    per region, as score.texture does per mask), SSIM only over the whole face (its masked
    blurs over the full map per region cost minutes on the shared machine)."""
    out = {}
    gains = score_texture.gain_match(pred, truth, mask)
    bp, bt = band(pred * gains, size), band(truth, size)
    # the band's support must not reach past the mask (the de-lit map is 0 where unseen)
    r = max(1, round(3 * 1.5 * size / 1024))
    inner = cv2.erode(mask.astype(np.uint8), np.ones((2 * r + 1,) * 2, np.uint8)) > 0
    for name, m in [("face", mask)] + [(r, mask & (labels == k)) for k, r in enumerate(regions.NAMES)]:
        if m.sum() < 50:
            continue
        if name == "face":
            n = score_texture.score(pred, truth, m)[0]["normalised"]
            row = {"psnr_db": n["psnr_db"], "ssim": n["ssim"], "ciede2000": n["ciede2000"]["mean"]}
        else:
            p = np.clip(pred[m] * score_texture.gain_match(pred, truth, m), 0, None)
            mse = float(((srgb_encode(np.clip(p, 0, 1)) - srgb_encode(truth[m])) ** 2).mean())
            de = score_texture.ciede2000(score_texture.linear_rgb_to_lab(p), score_texture.linear_rgb_to_lab(truth[m]))
            row = {"psnr_db": float(10 * np.log10(1.0 / max(mse, 1e-30))), "ciede2000": float(de.mean())}
        mi = m & inner
        row["detail_ratio"] = float((bp[mi] ** 2).sum() / max((bt[mi] ** 2).sum(), 1e-30))
        row["band_psnr_db"] = float(10 * np.log10(1.0 / max(((bp[mi] - bt[mi]) ** 2).mean(), 1e-30)))
        out[name] = row
    return out


def angular_error(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    p = pred / np.maximum(np.linalg.norm(pred, axis=-1, keepdims=True), 1e-9)
    t = truth / np.maximum(np.linalg.norm(truth, axis=-1, keepdims=True), 1e-9)
    return float(np.degrees(np.arccos(np.clip((p * t).sum(-1), -1, 1)))[mask].mean())


def score_head(o: Path, subject: Path, bases: tb.RegionalBases) -> dict:
    size = bases.hi
    truth = up(artefacts.read_exr(subject / "albedo.exr"), size)
    truth_n = tb.read_normal(subject / "normal.exr", size)
    rf = o / "regional-fit"
    weight = cv2.imread(str(rf / "weight_512.png"), cv2.IMREAD_GRAYSCALE)
    mask = (cv2.resize(weight, (size, size), interpolation=cv2.INTER_NEAREST) > 0) & (bases.labels_hi != regions.OUTSIDE)
    coeffs = dict(np.load(rf / "coefficients.npz"))
    rf_doc = json.loads((rf / "regional-fit.json").read_text())
    raw, _ = regional.synthesize(bases, coeffs)
    preds = {"global": up(artefacts.read_exr(o / "optimize" / "albedo.exr"), size),
             "delit-lo": up(artefacts.read_exr(rf / "delit_512.exr"), size),
             "regional-raw": raw,
             "regional": artefacts.read_exr(rf / "albedo_2048.exr")[..., :3]}
    normals = {"flat": np.dstack([np.zeros((size, size, 2), np.float32), np.ones((size, size), np.float32)]),
               "regional": artefacts.read_exr(rf / "normal_2048.exr")[..., :3]}
    ref = o / "refine-maps"
    if (ref / "albedo.exr").exists():
        preds["refined"] = up(artefacts.read_exr(ref / "albedo.exr"), size)
    if (ref / "normal.exr").exists():
        normals["refined"] = tb.read_normal(ref / "normal.exr", size)
    return {"mask_texels": int(mask.sum()),
            "albedo": {k: albedo_metrics(v, truth, mask, bases.labels_hi, size) for k, v in preds.items()},
            "normal_deg": {k: angular_error(v, truth_n, mask) for k, v in normals.items()},
            "seconds": rf_doc["timings"]["total_s"], "settings": rf_doc["settings"]}


def mean_over(heads: list[dict]) -> dict:
    out: dict = {"albedo": {}, "normal_deg": {}}
    for row in ROWS:
        per = [h["albedo"][row] for h in heads if row in h["albedo"]]
        if not per:
            continue
        out["albedo"][row] = {}
        for region in ["face", *regions.NAMES]:
            vals = [p[region] for p in per if region in p]
            if vals:
                out["albedo"][row][region] = {k: float(np.mean([v[k] for v in vals if k in v])) for k in vals[0]}
    for k in {k for h in heads for k in h["normal_deg"]}:
        out["normal_deg"][k] = float(np.mean([h["normal_deg"][k] for h in heads if k in h["normal_deg"]]))
    return out


def table(summary: dict, n: int) -> list[str]:
    rows = [r for r in ROWS if r in summary["albedo"]]
    lines = [f"**Albedo over the visible face, {n} held-out heads (mean), gain-normalised**", "",
             "| row | PSNR dB | SSIM | CIEDE2000 | detail ratio | band PSNR dB |", "|---|---|---|---|---|---|"]
    for r in rows:
        f = summary["albedo"][r]["face"]
        lines.append(f"| {r} | {f['psnr_db']:.2f} | {f['ssim']:.3f} | {f['ciede2000']:.2f} | "
                     f"{f['detail_ratio']:.2f} | {f['band_psnr_db']:.2f} |")
    lines += ["", "**PSNR dB per region**", "", "| row | " + " | ".join(regions.NAMES) + " |",
              "|---|" + "---|" * len(regions.NAMES)]
    for r in rows:
        a = summary["albedo"][r]
        lines.append(f"| {r} | " + " | ".join(f"{a[g]['psnr_db']:.2f}" if g in a else "-" for g in regions.NAMES) + " |")
    lines += ["", "**Detail ratio per region**", "", "| row | " + " | ".join(regions.NAMES) + " |",
              "|---|" + "---|" * len(regions.NAMES)]
    for r in rows:
        a = summary["albedo"][r]
        lines.append(f"| {r} | " + " | ".join(f"{a[g]['detail_ratio']:.2f}" if g in a else "-" for g in regions.NAMES) + " |")
    lines += ["", "**Normal map mean angular error (deg)**: " + ", ".join(
        f"{k} {v:.2f}" for k, v in sorted(summary["normal_deg"].items()))]
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--heads", type=int, default=3)
    ap.add_argument("--seed", type=int, default=4000, help="population seed of the held-out heads")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--bases", type=Path, default=Path("models/texture"))
    ap.add_argument("--model", type=Path, default=Path("models/ict"))
    ap.add_argument("--albedo", type=Path, default=Path("models/albedo"))
    ap.add_argument("--work", type=Path, default=Path("results/eval_texture/work"), help="captures and views")
    ap.add_argument("--out", type=Path, default=Path("results/eval_texture"))
    ap.add_argument("--force", action="append", default=[], choices=list(STEPS) + ["all"], metavar="STEP")
    a = ap.parse_args()
    a.ict, a.no_ffhq = a.model, True
    run = Runner(a.out / "logs", set(a.force))
    bases = tb.load(a.bases) if (a.bases / "texture-bases.json").exists() else None
    size = bases.hi if bases is not None else 1024
    pop = a.work / "population"
    run.step("capture", "population", pop / "dataset.json", [], nice(
        "synth", "heads", "--model", a.model, "--n", a.heads, "--seed", a.seed, "--resolution", size, "--out", pop))
    heads = []
    for i in range(a.heads):
        sub = {"name": f"pop{a.seed}-{i:02d}", "kind": "population", "index": i, "seed": a.seed + i}
        prepare(sub, a, run)
        w, o = a.work / sub["name"], a.out / sub["name"]
        o.mkdir(parents=True, exist_ok=True)
        run.step("fit-init", f"{sub['name']}/fit-init", o / "fit-init", [w / "views"],
                 nice("fit-init", w / "views", "--out", o / "fit-init", "--model", a.model, "--albedo", a.albedo))
        run.step("optimize", f"{sub['name']}/optimize", o / "optimize", [w / "views", o / "fit-init"],
                 nice("optimize", w / "views", o / "fit-init", "--out", o / "optimize", "--model", a.model,
                      "--albedo", a.albedo, "--quiet"))
        if bases is None:
            print(f"  skip regional-fit: no bases at {a.bases}")
            continue
        st = run.step("regional-fit", f"{sub['name']}/regional-fit", o / "regional-fit", [o / "optimize", a.bases],
                      nice("regional-fit", w / "views", o / "optimize", "--out", o / "regional-fit",
                           "--bases", a.bases, "--model", a.model))
        if st["ok"] and (o / "regional-fit" / "regional-fit.json").exists():
            h = score_head(o, pop / "subjects" / f"{i:04d}", bases)
            h["name"] = sub["name"]
            heads.append(h)
            print(f"  {sub['name']}: " + ", ".join(f"{k} {v['face']['psnr_db']:.2f} dB" for k, v in h["albedo"].items()))
    if not heads:
        return 1
    summary = {"heads": [h["name"] for h in heads], "seed": a.seed, "bases": str(a.bases),
               "resolution": {"lo": bases.lo, "hi": bases.hi}, "mean": mean_over(heads), "per_head": heads}
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "summary.json").write_text(json.dumps(summary, indent=1))
    lines = table(summary["mean"], len(heads))
    (a.out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
