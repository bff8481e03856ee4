"""Face error of optimize on the robustness test scene and each simulator difficulty (issue 15).

Builds the scenes of tests/test_optimize_robust.py (tests/test_optimize.make_scene: 3 views,
200 px) under OUT/scenes once, fits each with the test's settings (96-px crops, 25 Adam steps +
depth refinement) and prints the mean face error in the front camera (mm) and its ratio to clean.

    nice -n 10 python scripts/eval_robust_knobs.py --out /tmp/knobs [--knobs clean,beard] \
        [--set '{"refine": {"outlier_k": 2}}'] [--seed 3 --beard-mm 5]

``--seed`` / ``--beard-mm``: other heads (make_scene's seed; the test's is 0) and beard thickness
(the test's 8 mm), scenes nobody tuned on.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from functools import partial
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from hifihead.model import package  # noqa: E402
from hifihead.synth.sensor import portrait_depth  # noqa: E402

import test_optimize as T  # noqa: E402
from test_optimize_robust import _error  # noqa: E402

KNOBS = {"clean": {}, "portrait": {"depth_fn": partial(portrait_depth, step_m=1.1e-3, smooth_px=1.0)},
         "beard": {"beard_mm": 8.0}, "smile": {"smile": 0.3}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--model", type=Path, default=ROOT / "models" / "ict")
    ap.add_argument("--knobs", default=",".join(KNOBS))
    ap.add_argument("--set", default="{}", help="settings overrides as JSON (nested)")
    ap.add_argument("--seed", type=int, default=0, help="scene seed (the head's identity and fit-init's error)")
    ap.add_argument("--beard-mm", type=float, default=KNOBS["beard"]["beard_mm"])
    a = ap.parse_args()
    knobs = {**KNOBS, "beard": {"beard_mm": a.beard_mm}}
    model = package.load(a.model)
    errors = {}
    for name in a.knobs.split(","):
        tag = name + (f"-seed{a.seed}" if a.seed else "")
        tag += f"-{a.beard_mm:g}mm" if knobs[name] != KNOBS[name] else ""
        scene = a.out / "scenes" / tag
        if not (scene / "truth.npz").exists():
            shutil.rmtree(scene, ignore_errors=True)
            scene.mkdir(parents=True)
            c, poses = T.make_scene(model, scene, seed=a.seed, **knobs[name])
            np.savez(scene / "truth.npz", c=c, **poses)
        z = np.load(scene / "truth.npz")
        poses = {g: z[g] for g in ("front", "left", "right")}
        fit = a.out / "fits" / tag
        shutil.rmtree(fit, ignore_errors=True)
        doc = T._run(model, a.model, scene, fit, **json.loads(a.set))
        errors[name] = _error(model, doc, z["c"], poses)
        ratio = f"  {errors[name] / errors['clean']:.2f} x clean" if "clean" in errors else ""
        print(f"{name}: {errors[name]:.3f} mm{ratio}  expressions {doc['settings']['expressions'] or 'off'}  "
              f"depth weights {[round(d['depth_weight'], 2) for d in doc['quality']['depth']]}", flush=True)


if __name__ == "__main__":
    main()
