#!/usr/bin/env python
"""Speed of optimize's geometry process (fitting/geometry_worker.py) on fixed inputs, in this process.

    python scripts/bench_geometry.py --inputs results/demo [--capture demo] [--runs 3] [--profile]
        [--out GEOMETRY.npz]     # the fitted identity and poses, to compare two trees bit for bit

Runs what optimize's second process computes, with the optimize rule's own settings and model
(from this tree's Snakemake dry run): the inputs and the views' depth qualities
(``geometry_worker.prepare``, once), then per run the Gauss-Newton depth fit from fit-init's
parameters and the vertex refinement, one after the other, and prints each run's wall and CPU
seconds of both and the load average. The stage itself runs the first beside the main process's
torch import and the second beside its appearance fit, so on two cores these are the parts'
lower bounds. ``--profile``: cProfile of the last run (internal time). Run it from another
tree's copy (``python OTHER/scripts/bench_geometry.py``) for that tree's code.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import shlex
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))
sys.path.insert(0, str(REPO / "scripts"))
from bench_stages import tree_commands  # noqa: E402


def rule_settings(capture: str) -> tuple[list[str], Path]:
    """The optimize rule's ``--set`` overrides and ``--model`` folder."""
    words = shlex.split(tree_commands(REPO, capture)["optimize"][0])
    sets = [words[i + 1] for i, w in enumerate(words) if w == "--set"]
    model = Path(words[words.index("--model") + 1]) if "--model" in words else REPO / "models/ict"
    return sets, model if model.is_absolute() else REPO / model


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--inputs", type=Path, default=REPO / "results/demo", help="a capture's results (views, fit-init)")
    ap.add_argument("--capture", default="demo", help="the capture name for the dry run")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--out", type=Path, help="write the last run's identity and poses (npz)")
    a = ap.parse_args()
    from hifihead.fitting import geometry_worker as GW
    from hifihead.fitting import settings as S

    sets, model_dir = rule_settings(a.capture)
    s = S.make(None, S.parse_overrides(sets))
    views = a.inputs / "views"
    inputs, dq = GW.prepare(views, a.inputs / "fit-init", model_dir, s)
    from hifihead.fitting import depth_refine, vertex_refine  # noqa: F401 - the imports, untimed

    prof = cProfile.Profile(time.perf_counter)
    with GW.blas_context(inputs.settings):
        for i in range(a.runs):
            refine = GW.make_refine(inputs.model, views, inputs.vdoc, inputs.views, inputs.settings, dq, [])
            last = a.profile and i == a.runs - 1
            if last:
                prof.enable()
            t0, c0 = time.perf_counter(), time.process_time()
            identity, poses, info, _ = refine(*GW.geometry_start(inputs), views_move=True)
            t1, c1 = time.perf_counter(), time.process_time()
            GW.vertex_refinement(inputs, views, poses, identity, dq, info)
            t2, c2 = time.perf_counter(), time.process_time()
            if last:
                prof.disable()
            print(f"run {i + 1}/{a.runs}: Gauss-Newton {t1 - t0:.2f} s wall, {c1 - c0:.2f} s CPU; vertex refinement "
                  f"{t2 - t1:.2f} s wall, {c2 - c1:.2f} s CPU (load {os.getloadavg()[0]:.1f})", flush=True)
    if a.out:
        np.savez(a.out, identity=np.asarray(identity), poses=np.asarray(poses))
    if a.profile:
        pstats.Stats(prof).sort_stats("tottime").print_stats(25)
    return 0


if __name__ == "__main__":
    sys.exit(main())
