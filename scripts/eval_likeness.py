"""Likeness of the fits by ranking among distractors (the paper's identity-verification Table).

For each held-out test head (a simulated capture under --tests, its fits under --fits), each
reconstruction is rendered (``score.stills.still_render``: its mesh + face albedo at the
front pose its stage estimated, a fixed lighting, fixed eye/mouth colours) and described
by three features (``score.likeness``): SFace (the identity loss's own network: circular),
uniform-LBP histograms (non-learned texture) and the FaceMesh landmark geometry. The
gallery is the test heads' own front photos (views/front/color.png, the photo the fit saw)
plus one capture photo each of --distractors other people (a synthetic population, seed
--distractor-seed, photographed by the capture simulator: ``score.stills.capture_photo``).
For the render of head i, the ranking percentage is the share of the other gallery photos
(distractors and the other test heads' photos) nearer than head i's own photo; top-1 when
none is. Rows:

  other photo (sanity)    the same head photographed in another simulated session (other
                          lighting, background, white balance, pose jitter): a feature that
                          works ranks it near 0 %
  ground truth, rendered  the true head rendered like the fits: the ceiling of render vs photo
  optimize                the default fit;  optimize, basis only: without its vertex refinement
  without identity loss   optimize with weights.identity=0 (--no-identity-fits, when given)
  fit-init                the landmark fit;  mean face: the model's mean shape and albedo

    python scripts/eval_likeness.py [--tests data/eval_test] [--fits results/eval_test_final]
        [--no-identity-fits results/likeness/opt-rgb] [--distractors 240] [--out results/likeness]

Distractor heads, photos and features are cached under OUT/distractors (seeded; rerun =
same numbers). Writes OUT/likeness.json, OUT/table.md (printed too) and OUT/probes/HEAD/*.png.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))

from hifihead import artefacts  # noqa: E402
from hifihead.albedo import model as albedo_model  # noqa: E402
from hifihead.capture.camera import Intrinsics  # noqa: E402
from hifihead.model import package  # noqa: E402
from hifihead.score import likeness, reconstructions, stills  # noqa: E402
from hifihead.synth import population  # noqa: E402
from hifihead.synth.scene import head_from_subject  # noqa: E402
from hifihead.synth.simulator import TRUEDEPTH_PORTRAIT  # noqa: E402

OTHER_SESSION = 50000           # capture seed offset of the "other photo" of a test head
PROBES = {"other-photo": "other photo of the person (sanity)", "truth": "ground truth, rendered (ceiling)",
          "optimize": "optimize (default)", "opt-basis": "optimize, basis shape only (no vertex refinement)",
          "opt-no-identity": "optimize without the identity loss", "fit-init": "fit-init (landmarks only)",
          "mean-face": "mean face (no identity)"}
FEATURE_NOTES = {"sface": "SFace (the identity loss's network: circular)",
                 "lbp": "uniform LBP, chi-square (non-learned, independent)",
                 "shape": "FaceMesh landmark geometry (partly fitted by the landmark term)"}


def distractor_features(a, model, describer) -> tuple[list[likeness.FaceFeatures], list[str]]:
    """Photos and features of the distractor population, generated on first use and cached."""
    root = a.out / "distractors"
    pop = root / "population"
    missing = [j for j in range(a.distractors) if not (pop / "subjects" / f"{j:04d}" / "params.json").exists()]
    if missing:
        print(f"distractor population: generating {len(missing)} heads (seed {a.distractor_seed})", flush=True)
        population.generate(a.model, pop, a.distractors, seed=a.distractor_seed, resolution=1024, index=False)
    cache = root / "features.npz"
    have = dict(np.load(cache, allow_pickle=False)) if cache.exists() else {}
    feats, names = [], []
    for j in range(a.distractors):
        key = f"{j:04d}"
        photo = root / "photos" / f"{key}.png"
        if not photo.exists():
            head = head_from_subject(pop / "subjects" / key, model)
            img, _, _ = stills.capture_photo(head, a.distractor_seed * 1000 + j)
            artefacts.write_image(photo, img)
        if f"{key}/sface" not in have:
            f = describer.describe(artefacts.read_image(photo))
            if f is None:
                print(f"  distractor {key}: no face found, left out", flush=True)
                have[f"{key}/none"] = np.zeros(0)
                continue
            have.update({f"{key}/sface": f.sface, f"{key}/lbp": f.lbp, f"{key}/shape": f.shape, f"{key}/points": f.points})
            if j % 20 == 19:
                artefacts.write_npz(cache, **have)
        if f"{key}/sface" in have:
            feats.append(likeness.FaceFeatures(have[f"{key}/sface"], have[f"{key}/lbp"], have[f"{key}/shape"],
                                               have[f"{key}/points"]))
            names.append(f"distractor-{key}")
    artefacts.write_npz(cache, **have)
    return feats, names


def distractor_render_features(a, model, describer) -> list[likeness.FaceFeatures]:
    """Still renders of the distractor heads (their own mesh + albedo, ``generic_head``,
    frontal pose) and their features, cached: the gallery of the render-side ranking."""
    root = a.out / "distractors"
    cache = root / "render_features.npz"
    have = dict(np.load(cache, allow_pickle=False)) if cache.exists() else {}
    light, feats = stills.still_lighting(), []
    for j in range(a.distractors):
        key = f"{j:04d}"
        if f"{key}/sface" not in have and f"{key}/none" not in have:
            sub = root / "population" / "subjects" / key
            v = artefacts.read_ply(sub / "mesh.ply")["vertices"].astype(np.float64)
            head = stills.generic_head(model, v, artefacts.read_exr(sub / "albedo.exr")[..., :3], str(sub))
            img = stills.still_render(head, stills.frontal_pose(head), TRUEDEPTH_PORTRAIT, light)
            artefacts.write_image(root / "renders" / f"{key}.png", img)
            f = describer.describe(img)
            if f is None:
                have[f"{key}/none"] = np.zeros(0)
            else:
                have.update({f"{key}/sface": f.sface, f"{key}/lbp": f.lbp, f"{key}/shape": f.shape,
                             f"{key}/points": f.points})
            if j % 20 == 19:
                artefacts.write_npz(cache, **have)
        if f"{key}/sface" in have:
            feats.append(likeness.FaceFeatures(have[f"{key}/sface"], have[f"{key}/lbp"], have[f"{key}/shape"],
                                               have[f"{key}/points"]))
    artefacts.write_npz(cache, **have)
    return feats


def _ranked(query: likeness.FaceFeatures, gallery: likeness.Gallery, spread: np.ndarray, own: int,
            with_distances: bool = True) -> dict:
    """Per feature the rank of gallery entry ``own`` for ``query`` (and, optionally, its distance
    and the others' median distance)."""
    row = {"face_found": True}
    for feat, d in likeness.distances(query, gallery, spread).items():
        pct, top1 = likeness.rank(d, own)
        row[feat] = {"rank_pct": pct, "top1": top1}
        if with_distances:
            row[feat].update(d_own=float(d[own]), d_others_median=float(np.median(np.delete(d, own))))
    return row


def rank_renders(photo: likeness.FaceFeatures, probes: dict[str, reconstructions.Posed], describer,
                 renders: list[likeness.FaceFeatures], spread: np.ndarray, save: Path) -> dict[str, dict]:
    """The reverse ranking: the person's photo as the query, the gallery = this probe's render
    (frontal pose) + the distractors' renders; the rank of the probe's render."""
    light, out = stills.still_lighting(), {}
    for name, posed in probes.items():
        img = stills.still_render(posed.head, stills.frontal_pose(posed.head), TRUEDEPTH_PORTRAIT, light)
        artefacts.write_image(save / f"{name}_frontal.png", img)
        f = describer.describe(img)
        out[name] = ({"face_found": False} if f is None else
                     _ranked(photo, likeness.Gallery.of([f] + renders), spread, 0, with_distances=False))
    return out


def test_heads(a) -> list[dict]:
    heads = []
    for d in sorted(p for p in a.tests.iterdir() if (p / "truth" / "truth.json").exists()):
        truth = artefacts.read_json(d / "truth" / "truth.json")
        views = artefacts.read_json(d / "views" / "views.json")
        front = next(v for v in views["views"] if v["group"] == "front")
        heads.append({"name": d.name, "dir": d, "truth": truth, "front": front,
                      "subject": REPO / truth["head"]["source"]})
    return heads


def probes_of(h: dict, a, model, mean_albedo) -> dict[str, reconstructions.Posed]:
    fits = a.fits / h["name"]
    out = {"truth": reconstructions.ground_truth(model, h["dir"] / "truth", h["subject"], h["front"]["frame"])}
    if (fits / "optimize" / "optimize.json").exists():
        opt = reconstructions.optimize_fit(model, fits / "optimize")
        out["optimize"] = opt
        out["opt-basis"] = reconstructions.optimize_fit(model, fits / "optimize", basis_only=True)
        out["mean-face"] = reconstructions.mean_face(model, mean_albedo, opt.model_to_camera)
    if a.no_identity_fits and (a.no_identity_fits / h["name"] / "optimize.json").exists():
        out["opt-no-identity"] = reconstructions.optimize_fit(model, a.no_identity_fits / h["name"])
    if (fits / "fit-init" / "fit-init.json").exists():
        out["fit-init"] = reconstructions.fit_init_fit(model, fits / "fit-init")
    return out


def rank_images(images: dict[str, np.ndarray], describer, gallery: likeness.Gallery, own: int,
                spread: np.ndarray, save: Path) -> dict[str, dict]:
    """Per probe image: per feature the rank of gallery photo ``own`` (and the distances)."""
    out = {}
    for name, img in images.items():
        artefacts.write_image(save / f"{name}.png", img)
        f = describer.describe(img)
        out[name] = {"face_found": False} if f is None else _ranked(f, gallery, spread, own)
    return out


def portrait(a, model, mean_albedo, describer, others: list[likeness.FaceFeatures], spread,
             renders: list[likeness.FaceFeatures], render_spread) -> dict:
    """The real portrait: its fit's renders ranked among the real photos of other people
    (--portrait-distractor) and every synthetic photo (``others``)."""
    views = artefacts.read_json(a.portrait / "views" / "views.json")
    front = next(v for v in views["views"] if v["group"] == "front")
    own = describer.describe(artefacts.read_image(a.portrait / "views" / front["color"]))
    if own is None:
        raise SystemExit("error: no face found in the portrait")
    real = [f for f in (describer.describe(artefacts.read_image(p)) for p in a.portrait_distractor) if f is not None]
    gallery = likeness.Gallery.of([own] + real + others)
    ci = front["color_intrinsics"]
    s = min(1.0, likeness.MAX_SIDE / max(ci["width"], ci["height"]))
    K = Intrinsics(ci["width"], ci["height"], ci["fx"], ci["fy"], ci["cx"], ci["cy"]).scaled(
        round(ci["width"] * s), round(ci["height"] * s))
    images = {"other-photo": artefacts.read_image(a.portrait_other)} if a.portrait_other else {}
    probes = {}
    if (a.portrait / "optimize" / "optimize.json").exists():
        probes["optimize"] = reconstructions.optimize_fit(model, a.portrait / "optimize")
        probes["opt-basis"] = reconstructions.optimize_fit(model, a.portrait / "optimize", basis_only=True)
        probes["mean-face"] = reconstructions.mean_face(model, mean_albedo, probes["optimize"].model_to_camera)
    if (a.portrait / "fit-init" / "fit-init.json").exists():
        probes["fit-init"] = reconstructions.fit_init_fit(model, a.portrait / "fit-init")
    light = stills.still_lighting()
    for name, posed in probes.items():
        images[name] = stills.still_render(posed.head, posed.model_to_camera, K, light)
    rows = rank_images(images, describer, gallery, 0, spread, a.out / "probes" / "portrait")
    rev = rank_renders(own, probes, describer, renders, render_spread, a.out / "probes" / "portrait")
    return {"gallery_size": len(gallery.sface), "real_distractors": len(real), "probes": rows, "reverse": rev}


def summarise(per: dict[str, dict]) -> dict[str, dict]:
    """Per probe over the heads: mean and median ranking %, top-1 rate per feature."""
    summary = {}
    for name in PROBES:
        rows = [per[h][name] for h in per if name in per[h]]
        if not rows:
            continue
        found = [r for r in rows if r["face_found"]]
        s = {"heads": len(rows), "face_found": len(found)}
        for feat in likeness.FEATURES:
            # a render without a detectable face counts as ranked last
            pct = [r[feat]["rank_pct"] if r["face_found"] else 100.0 for r in rows]
            s[feat] = {"mean_rank_pct": float(np.mean(pct)), "median_rank_pct": float(np.median(pct)),
                       "top1_rate": float(np.mean([r["face_found"] and r[feat]["top1"] for r in rows]))}
        if len(rows) < len(per) and name != "optimize":
            # a probe run on fewer heads: the default's numbers on those same heads, beside it
            same = [per[h]["optimize"] for h in per if name in per[h] and "optimize" in per[h]]
            s["optimize_on_the_same_heads"] = {feat: float(np.mean([r[feat]["rank_pct"] if r["face_found"] else 100.0
                                                                    for r in same])) for feat in likeness.FEATURES}
        summary[name] = s
    return summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tests", type=Path, default=REPO / "data/eval_test", help="test captures (HEAD/truth, HEAD/views)")
    ap.add_argument("--fits", type=Path, default=REPO / "results/eval_test_final", help="HEAD/optimize, HEAD/fit-init")
    ap.add_argument("--no-identity-fits", type=Path, default=None, help="HEAD/ optimize folders run with weights.identity=0")
    ap.add_argument("--model", type=Path, default=REPO / "models/ict")
    ap.add_argument("--albedo", type=Path, default=REPO / "models/albedo")
    ap.add_argument("--heads", type=int, default=None, help="only the first N test heads")
    ap.add_argument("--distractors", type=int, default=240)
    ap.add_argument("--distractor-seed", type=int, default=7700)
    ap.add_argument("--out", type=Path, default=REPO / "results/likeness")
    ap.add_argument("--portrait", type=Path, default=None, help="a real capture's folder with views/, fit-init/, optimize/")
    ap.add_argument("--portrait-other", type=Path, default=None, help="another photo of the portrait's person (sanity)")
    ap.add_argument("--portrait-distractor", type=Path, action="append", default=[],
                    help="a real photo of someone else for the portrait's gallery (repeatable)")
    a = ap.parse_args()
    t0 = time.perf_counter()
    model = package.load(a.model)
    mean_albedo = albedo_model.load(a.albedo).mean[..., :3]
    describer = likeness.FaceDescriber()
    d_feats, d_names = distractor_features(a, model, describer)
    heads = test_heads(a)[:a.heads]
    own = []
    for h in heads:
        f = describer.describe(artefacts.read_image(h["dir"] / "views" / h["front"]["color"]))
        if f is None:
            raise SystemExit(f"error: no face found in {h['name']}'s front photo")
        own.append(f)
    gallery = likeness.Gallery.of(own + d_feats)
    spread = gallery.shape_spread()
    light = stills.still_lighting()
    r_feats = distractor_render_features(a, model, describer)
    r_spread = likeness.Gallery.of(r_feats).shape_spread()
    per: dict[str, dict] = {}
    per_rev: dict[str, dict] = {}
    for i, h in enumerate(heads):
        ci = h["front"]["color_intrinsics"]
        K = Intrinsics(ci["width"], ci["height"], ci["fx"], ci["fy"], ci["cx"], ci["cy"])
        images = {}
        other, _, _ = stills.capture_photo(head_from_subject(h["subject"], model), int(h["truth"]["seed"]) + OTHER_SESSION)
        images["other-photo"] = other
        probes = probes_of(h, a, model, mean_albedo)
        for name, posed in probes.items():
            images[name] = stills.still_render(posed.head, posed.model_to_camera, K, light)
        per[h["name"]] = rank_images(images, describer, gallery, i, spread, a.out / "probes" / h["name"])
        per_rev[h["name"]] = rank_renders(own[i], probes, describer, r_feats, r_spread, a.out / "probes" / h["name"])
        print(f"{h['name']}: " + "  ".join(f"{n} " + "/".join(f"{per[h['name']][n][k]['rank_pct']:.1f}"
              for k in likeness.FEATURES) for n in images if per[h["name"]][n]["face_found"]), flush=True)
    summary = summarise(per)
    summary_rev = summarise(per_rev)
    real = portrait(a, model, mean_albedo, describer, own + d_feats, spread, r_feats, r_spread) if a.portrait else None
    n_gallery = len(own) + len(d_feats)
    cmd = "python scripts/eval_likeness.py " + " ".join(sys.argv[1:])
    lines = [f"Likeness by ranking (paper's Table tab:id). Command: `{cmd}`", "",
             f"{len(heads)} test heads; gallery: their {len(own)} front photos + {len(d_feats)} distractor photos "
             f"(population seed {a.distractor_seed}); ranking % = share of the other {n_gallery - 1} photos nearer "
             "to the render than the person's own photo (mean over heads; lower is better; chance 50 %); "
             "top-1 = share of heads whose own photo is the nearest.", "",
             "| probe | heads | " + " | ".join(f"{k} rank % | {k} top-1" for k in likeness.FEATURES) + " |",
             "|---|---|" + "---|---|" * len(likeness.FEATURES)]
    for name, s in summary.items():
        lines.append(f"| {PROBES[name]} | {s['heads']} | " + " | ".join(
            f"{s[k]['mean_rank_pct']:.1f} | {100 * s[k]['top1_rate']:.0f} %" for k in likeness.FEATURES) + " |")
    lines += ["", f"Reverse (the issue's \"rank of the render among the population's renders\"): the person's photo "
              f"is the query, the gallery = the probe's render + {len(r_feats)} distractor heads rendered the same "
              "way (their true mesh and albedo, frontal pose); ranking % of the probe's render:", "",
              "| probe | heads | " + " | ".join(f"{k} rank % | {k} top-1" for k in likeness.FEATURES) + " |",
              "|---|---|" + "---|---|" * len(likeness.FEATURES)]
    for name, s in summary_rev.items():
        lines.append(f"| {PROBES[name]} | {s['heads']} | " + " | ".join(
            f"{s[k]['mean_rank_pct']:.1f} | {100 * s[k]['top1_rate']:.0f} %" for k in likeness.FEATURES) + " |")
    for name, s in summary.items():
        if "optimize_on_the_same_heads" in s:
            lines += ["", f"{PROBES[name]} ran on {s['heads']} heads; optimize (default) on those heads: " + ", ".join(
                f"{k} {v:.1f} %" for k, v in s["optimize_on_the_same_heads"].items()) + "."]
    if real:
        lines += ["", f"Real portrait ({a.portrait}): its own photo among {real['gallery_size'] - 1} others "
                  f"({real['real_distractors']} real, the rest synthetic): ranking % per feature", "",
                  "| probe | " + " | ".join(likeness.FEATURES) + " |", "|---|" + "---|" * len(likeness.FEATURES)]
        for name, r in real["probes"].items():
            lines.append(f"| {PROBES[name]} | " + " | ".join(
                f"{r[k]['rank_pct']:.1f}" if r["face_found"] else "no face" for k in likeness.FEATURES) + " |")
    if real:
        lines += ["", "Real portrait, reverse (its photo the query; its fit's render among the distractor renders): "
                  "ranking %", "", "| probe | " + " | ".join(likeness.FEATURES) + " |",
                  "|---|" + "---|" * len(likeness.FEATURES)]
        for name, r in real["reverse"].items():
            lines.append(f"| {PROBES[name]} | " + " | ".join(
                f"{r[k]['rank_pct']:.1f}" if r["face_found"] else "no face" for k in likeness.FEATURES) + " |")
    lines += ["", "Features: " + "; ".join(f"{k} = {v}" for k, v in FEATURE_NOTES.items()) + "."]
    table = "\n".join(lines)
    print(table)
    (a.out / "table.md").write_text(table + "\n")
    artefacts.write_json(a.out / "likeness.json", {
        "command": cmd, "tests": str(a.tests), "fits": str(a.fits),
        "no_identity_fits": str(a.no_identity_fits) if a.no_identity_fits else None,
        "distractors": {"n": len(d_feats), "population_seed": a.distractor_seed, "names": d_names},
        "gallery_size": n_gallery, "features": FEATURE_NOTES, "probes": PROBES, "summary": summary,
        "per_head": per, "reverse": {"summary": summary_rev, "per_head": per_rev}, "portrait": real, "seconds": time.perf_counter() - t0})
    print(f"wrote {a.out / 'table.md'}, {a.out / 'likeness.json'} ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
