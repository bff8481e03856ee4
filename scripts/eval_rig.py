"""Additive basis vs deformation transfer, measured (the numbers of docs/rig.md).

Heads: ICT's mean; heads far from it (first 20 identity modes at +-2.5 and +-3 sigma, random
signs, the rest N(0, 1), several seeds); synth-heads population heads (a full random
identity plus the non-linear face detail of synth/heads.py) with the back of the head and
the ears pushed off the ICT span (a smooth 6 % widening of regions B u C and random bumps).
For each head and method: every ARKit target at weight 1 and the combinations of
rig.evaluate.all_poses, measured by rig.evaluate.rig_metrics.

    python scripts/eval_rig.py [--seeds 3] [--out results/eval_rig.json]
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
sys.path.insert(0, str(REPO / "tests"))

from hifihead.model import package  # noqa: E402
from hifihead.rig import build, evaluate, measures  # noqa: E402
from hifihead.rig.anatomy import anatomy  # noqa: E402
from hifihead.synth import heads  # noqa: E402
from test_rig import far_head  # noqa: E402


def off_span_head(model, seed: int) -> np.ndarray:
    """A population head with its back (B u C, outside the face) moved off the ICT span."""
    rng = np.random.default_rng([seed, 77])
    v = heads.make_head(model, rng).vertices
    w = np.clip(model.regions["back_head_B"] + model.regions["intermediate_C"] - model.regions["face_A"], 0, 1)
    centre = v[model.regions["back_head_B"] > 0.5].mean(0)
    d = 0.06 * (v - centre) * np.array([1.0, 0.3, 0.5])
    for _ in range(4):
        c = v[rng.choice(np.flatnonzero(w > 0.9))]
        sig = rng.uniform(0.02, 0.04)
        amp = rng.uniform(-0.004, 0.004)
        d += amp * np.exp(-np.sum((v - c) ** 2, 1) / (2 * sig ** 2))[:, None] * (v - centre) / np.linalg.norm(v - centre, axis=1, keepdims=True)
    return v + w[:, None] * d


def summary(m: dict) -> dict:
    """Worst gaps and penetration; crossings a pose adds over the head's own neutral, summed
    over the poses (a far head's neutral already has some: identity modes move lips and lids
    through teeth and eyeballs)."""
    si = m["self_intersections"]
    base = si["neutral"]
    tests = sorted({t for p in si.values() for t in p})
    added = {t: sum(max(0, p[t] - base.get(t, 0)) for k, p in si.items() if t in p and k != "neutral") for t in tests}
    pen = m["eye_penetration_mm"]
    return {"lid_gap_mm": max(m["lid_gap_mm"].values()), "lip_gap_mm": m["lip_gap_mm"]["mouthClose"],
            "eye_penetration_mm": max(pen.values()), "eye_penetration_neutral_mm": pen["neutral"],
            "crossings_added": added, "crossings_neutral": base}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--out", type=Path, default=REPO / "results" / "eval_rig.json")
    args = ap.parse_args()
    model = package.load(REPO / "models" / "ict")
    anat = anatomy(model)
    cases = {"mean": model.mean.astype(np.float64)}
    for s in range(args.seeds):
        cases[f"far2.5_s{s}"] = far_head(model, s, 2.5)
        cases[f"far3_s{s}"] = far_head(model, 100 + s, 3.0)
        cases[f"population_offspan_s{s}"] = off_span_head(model, s)
    poses = evaluate.all_poses()
    results = {}
    for name, v in cases.items():
        centres = {s: measures.sphere_fit(v[anat.eyeball[s]])[0] for s in ("left", "right")}
        results[name] = {}
        for method in build.METHODS:
            t = time.perf_counter()
            rig = build.build(model, v, method, centres)
            m = evaluate.rig_metrics(model, rig, v, poses)
            results[name][method] = {"summary": summary(m), "lid_overclose": rig.lid_scale, "metrics": m,
                                     "seconds": time.perf_counter() - t}
            print(name, method, json.dumps(results[name][method]["summary"]), rig.lid_scale, flush=True)
    totals = {}
    for method in build.METHODS:
        s = [results[c][method]["summary"] for c in cases]
        totals[method] = {"lid_gap_mm_max": max(x["lid_gap_mm"] for x in s),
                          "lip_gap_mm_max": max(x["lip_gap_mm"] for x in s),
                          "eye_penetration_mm_max": max(x["eye_penetration_mm"] for x in s),
                          "crossings_added_total": {t: sum(x["crossings_added"].get(t, 0) for x in s)
                                                    for t in s[0]["crossings_added"]}}
    print(json.dumps(totals, indent=1))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"cases": list(cases), "totals": totals, "results": results}, indent=1))


if __name__ == "__main__":
    main()
