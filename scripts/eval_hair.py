"""Hair estimation on simulated captures with hair truth: style accuracy, colour error, mask IoU.

    python scripts/eval_hair.py --work results/eval-hair --n 24 --frames 30 --iterations 60

Per subject i (population head i of a fresh population, --seed, 1000 by default; style i mod 13 of the
simulator's styles): 'synth capture --hair STYLE', select-frames, fit-init, optimize, a
minimal rig folder (neutral.ply = optimize's mesh), then 'hifihead hair'. Existing steps are
reused, so the run can be resumed. Reports
- style top-1: the chosen style is the simulated one;
- same length class: the chosen style's length class (bald / above ears / to chin / to
  shoulders) is the simulated one's;
- colour CIEDE2000 between hair.json's linear colour and the strand albedo, raw and after the
  per-channel gain that maps optimize's face albedo onto the true face albedo (optimize's
  albedo and light share a scale ambiguity; the same normalisation as 'hifihead score
  texture' uses);
- hair-mask IoU of every view against the rendered truth mask (subjects with hair).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

from hifihead import artefacts  # noqa: E402
from hifihead.capture.camera import rotate_image  # noqa: E402
from hifihead.hair import styles as library_styles  # noqa: E402
from hifihead.score.texture import ciede2000, linear_rgb_to_lab  # noqa: E402
from hifihead.synth import scalp_hair  # noqa: E402


def run(cmd: list[str], log: Path) -> None:
    with open(log, "a") as f:
        f.write(" ".join(cmd) + "\n")
        f.flush()
        subprocess.run(["nice", "-n", "10", *cmd], check=True, stdout=f, stderr=subprocess.STDOUT)


def make_subject(work: Path, i: int, args) -> Path:
    d = work / f"sub{i:04d}"
    d.mkdir(parents=True, exist_ok=True)
    log = d / "log.txt"
    style = scalp_hair.STYLES[i % len(scalp_hair.STYLES)]
    subject = work / "population" / "subjects" / f"{i:04d}"
    steps = [
        ("truth", ["hifihead", "synth", "capture", "--subject", str(subject), "--model", args.model, "--out", str(d / "capture"),
                   "--truth", str(d / "truth"), "--frames", str(args.frames), "--hair", style, "--seed", str(100 + i),
                   "--workers", "1", "--blur-fraction", "0"]),
        ("views", ["hifihead", "select-frames", str(d / "capture"), "--out", str(d / "views"), "--model", args.model, "--workers", "1"]),
        ("fit-init", ["hifihead", "fit-init", str(d / "views"), "--out", str(d / "fit-init"), "--model", args.model, "--albedo", args.albedo]),
        ("optimize", ["hifihead", "optimize", str(d / "views"), str(d / "fit-init"), "--out", str(d / "optimize"), "--model", args.model,
                      "--albedo", args.albedo, "--quiet", "--set", f"iterations={args.iterations}"]),
    ]
    for out, cmd in steps:
        if not (d / out).is_dir():
            run(cmd, log)
    if args.prepare:
        return d
    rig = d / "rig"
    if not rig.is_dir():
        rig.mkdir()
        (rig / "neutral.ply").write_bytes((d / "optimize" / "mesh.ply").read_bytes())
        artefacts.write_json(rig / "rig.json", {"format": "hifihead.rig/2", "note": "neutral.ply = optimize/mesh.ply"})
    if args.rerun_hair or not (d / "hair").is_dir():
        if (d / "hair").is_dir():
            import shutil
            shutil.rmtree(d / "hair")
        run(["hifihead", "hair", str(d / "views"), str(rig), "--out", str(d / "hair"), "--library", args.library,
             "--model", args.model], log)
    return d


def skin_gain(d: Path) -> np.ndarray:
    """Per-channel true / optimized face albedo (medians over the face tile)."""
    est = artefacts.read_exr(d / "optimize" / "albedo.exr")[..., :3]
    gt = artefacts.read_exr(d / "truth" / "albedo.exr")[..., :3]
    gt = cv2.resize(gt, (est.shape[1], est.shape[0]), interpolation=cv2.INTER_AREA)
    m = (gt.sum(-1) > 0.05) & (est.sum(-1) > 0.05)
    return np.median(gt[m], 0) / np.maximum(np.median(est[m], 0), 1e-6)


def mask_iou(d: Path, truth: dict) -> list[float]:
    """IoU of every view's hair mask against the truth mask of the same frame (upright)."""
    views = artefacts.read_json(d / "views" / "views.json")
    hair = artefacts.read_json(d / "hair" / "hair.json")
    out = []
    for v in views["views"]:
        rel = hair["files"]["masks"].get(v["group"])
        if rel is None:
            continue
        est = artefacts.read_image(d / "hair" / rel) > 127
        gt = artefacts.read_image(d / "truth" / truth["hair"]["masks"].format(index=v["frame"])) > 127
        gt = rotate_image(gt.astype(np.uint8), truth["rotation_to_upright"]) > 0
        union = (est | gt).sum()
        out.append(float((est & gt).sum() / union) if union else 1.0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("results/eval-hair"))
    ap.add_argument("--n", type=int, default=24)
    ap.add_argument("--seed", type=int, default=1000, help="population seed (tune on one, report on another)")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--iterations", type=int, default=60, help="optimize iterations (150 = the default setting)")
    ap.add_argument("--model", default="models/ict")
    ap.add_argument("--albedo", default="models/albedo")
    ap.add_argument("--library", default="models/hair")
    ap.add_argument("--rerun-hair", action="store_true", help="run 'hifihead hair' again on existing subjects")
    ap.add_argument("--existing", action="store_true", help="only score subjects whose optimize folder exists")
    ap.add_argument("--out", type=Path, help="write the results as JSON here")
    ap.add_argument("--subjects", help="comma-separated subject indices (default: all of --n)")
    ap.add_argument("--prepare", action="store_true", help="only make the captures and fits (no hair, no scores)")
    args = ap.parse_args()
    pop = args.work / "population"
    args.work.mkdir(parents=True, exist_ok=True)
    if not (pop / "dataset.json").is_file():
        run(["hifihead", "synth", "heads", "--model", args.model, "--n", str(args.n), "--seed", str(args.seed), "--resolution", "256",
             "--out", str(pop)], args.work / "population.log")
    by_name = {s.name: s for s in library_styles.STYLES}
    rows = []
    indices = [int(x) for x in args.subjects.split(",")] if args.subjects else range(args.n)
    for i in indices:
        if args.existing and not (args.work / f"sub{i:04d}" / "optimize" / "optimize.json").is_file():
            continue
        try:
            d = make_subject(args.work, i, args)
        except subprocess.CalledProcessError as e:
            print(f"sub{i:04d}: failed ({e.cmd[1]}), see its log.txt", file=sys.stderr)
            continue
        if args.prepare:
            print(f"{d.name}: prepared", flush=True)
            continue
        truth = artefacts.read_json(d / "truth" / "truth.json")
        est = artefacts.read_json(d / "hair" / "hair.json")
        t = truth["hair"]
        row = {"subject": d.name, "truth": t["style"], "chosen": est["style"], "truth_class": t["length_class"],
               "chosen_class": by_name[est["style"]].length_class if est["style"] in by_name else est["length_class"],
               "inside_vertices": est["metrics"]["inside_vertices"], "n_triangles": est["metrics"]["n_triangles"]}
        if t["colour_linear"] is not None and est["colour"]["measured"]:
            lin_t = np.asarray(t["colour_linear"])
            lin_e = np.asarray(est["colour"]["linear"])
            row["ciede2000_raw"] = float(ciede2000(linear_rgb_to_lab(lin_e), linear_rgb_to_lab(lin_t)))
            row["ciede2000_gain"] = float(ciede2000(linear_rgb_to_lab(lin_e * skin_gain(d)), linear_rgb_to_lab(lin_t)))
        if t.get("masks"):
            row["iou"] = mask_iou(d, truth)
        rows.append(row)
        print(json.dumps(row))
    if args.prepare:
        return
    n = len(rows)
    top1 = np.mean([r["truth"] == r["chosen"] for r in rows])
    same = np.mean([r["truth_class"] == r["chosen_class"] for r in rows])
    de_raw = [r["ciede2000_raw"] for r in rows if "ciede2000_raw" in r]
    de_gain = [r["ciede2000_gain"] for r in rows if "ciede2000_gain" in r]
    ious = [x for r in rows for x in r.get("iou", [])]
    summary = {"subjects": n, "style_top1": float(top1), "same_length_class": float(same),
               "ciede2000_raw_median": float(np.median(de_raw)) if de_raw else None,
               "ciede2000_gain_median": float(np.median(de_gain)) if de_gain else None,
               "ciede2000_gain_mean": float(np.mean(de_gain)) if de_gain else None,
               "mask_iou_mean": float(np.mean(ious)) if ious else None, "mask_iou_median": float(np.median(ious)) if ious else None,
               "views_scored": len(ious), "max_inside_vertices": max(r["inside_vertices"] for r in rows) if rows else None,
               "max_triangles": max(r["n_triangles"] for r in rows) if rows else None,
               "bald_correct": [r["chosen"] == "bald" for r in rows if r["truth"] == "bald"]}
    print(json.dumps(summary, indent=1))
    if args.out:
        args.out.write_text(json.dumps({"summary": summary, "subjects": rows}, indent=1))


if __name__ == "__main__":
    main()
