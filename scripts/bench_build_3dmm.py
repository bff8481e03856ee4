"""Benchmark ``hifihead build-3dmm``: wall time and peak memory (max RSS) of a run.

Each configuration runs the CLI in a child process under ``/usr/bin/time -v`` (peak RSS of
the whole process, all allocations included), with ``nice -n 5``: the machine's 2 cores are
shared with other work, so the load average before and after is recorded with the numbers.

    .venv/bin/python scripts/bench_build_3dmm.py data/population64 --config small
    .venv/bin/python scripts/bench_build_3dmm.py data/population64 --config full --full-out models/augmented

small: 4,000 generated models (4 test sets of 1,000); full: 100,000 (the paper's scale).
final-state: the memory of a full run's last iteration without its hour of compute: the model
set of a finished run (``--replay LOG``, its build-3dmm-log.json: the 200 sources plus every
model it added) is rebuilt in a fresh process, then one PCA and one fit of a 1,000-model
test set, as in the run's last inner iteration; peak RSS by getrusage, timings per step.

    .venv/bin/python scripts/bench_build_3dmm.py data/population64 --config final-state \
        --replay models/augmented/build-3dmm-log.json

Results: results/bench_build_3dmm/<config>.json (one document per configuration).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {"small": 4_000, "full": 100_000, "final-state": None}


def _time_v(stderr: str) -> dict:
    """Wall seconds and max RSS (MB) from ``/usr/bin/time -v`` output."""
    wall = re.search(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): (\S+)", stderr).group(1)
    secs = 0.0
    for part in wall.split(":"):
        secs = secs * 60 + float(part)
    rss_kb = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", stderr).group(1))
    user = float(re.search(r"User time \(seconds\): (\S+)", stderr).group(1))
    system = float(re.search(r"System time \(seconds\): (\S+)", stderr).group(1))
    return {"wall_s": secs, "max_rss_mb": rss_kb / 1024, "cpu_s": user + system}


def run(dataset: Path, config: str, out: Path, model: Path, seed: int) -> dict:
    n = CONFIGS[config]
    exe = Path(sys.executable).with_name("hifihead")
    cmd = ["/usr/bin/time", "-v", "nice", "-n", "5", str(exe), "build-3dmm", str(dataset), "--model", str(model),
           "--out", str(out), "--n-generated", str(n), "--seed", str(seed), "--held-out", "0",
           "--log", str(ROOT / "results" / "bench_build_3dmm" / f"{config}.running-log.json")]
    load_before = os.getloadavg()
    t0 = time.time()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if proc.returncode != 0:
        sys.stderr.write(proc.stderr[-4000:])
        raise SystemExit(f"build-3dmm failed ({proc.returncode})")
    doc = {"config": config, "n_generated": n, "dataset": str(dataset), "out": str(out), "command": " ".join(cmd),
           "started_unix": t0, **_time_v(proc.stderr), "load_before": load_before, "load_after": os.getloadavg(),
           "cores": os.cpu_count()}
    log = json.loads((ROOT / out / "build-3dmm-log.json").read_text()) if not out.is_absolute() else \
        json.loads((out / "build-3dmm-log.json").read_text())
    doc["result"] = log["result"]
    return doc


def final_state(dataset: Path, replay: Path, model_dir: Path) -> dict:
    """Rebuild a finished run's final model set and do its last iteration's work; measure."""
    import resource

    import numpy as np

    sys.path.insert(0, str(ROOT / "tools"))
    from hifihead.augment import build, iterative
    from hifihead.augment import generate as gen
    from hifihead.model import package

    log = json.loads(replay.read_text())
    seed, n_generated = log["settings"]["seed"], log["settings"]["n_generated"]
    t = {}
    t0 = time.time()
    model = package.load(ROOT / model_dir)
    sources = build.load_sources(build.source_meshes(ROOT / dataset), model.n_vertices)
    faces, _ = build.face_set(model, sources)
    t["load_s"] = time.time() - t0
    rss = {"after_load_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    t0 = time.time()
    ms = iterative.ModelSet(faces.sources)
    for e in log["iterations"]:
        added = e["added"] + [i ^ 1 for i in e["added"]]
        ms.add(gen.generate_batch(faces, added, seed))
    t["rebuild_set_s"] = time.time() - t0
    rss["after_set_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t0 = time.time()
    basis = ms.pca(log["settings"]["variance"], log["settings"]["max_components"])
    t["pca_s"] = time.time() - t0
    t0 = time.time()
    test = np.random.default_rng(0).choice(n_generated, 1000, replace=False)
    shapes = np.concatenate([gen.generate_batch(faces, test[i:i + 250], seed).astype(np.float32)
                             for i in range(0, 1000, 250)])
    err = np.concatenate([iterative.fit_errors(basis, shapes[i:i + 250]) for i in range(0, 1000, 250)])
    t["test_set_s"] = time.time() - t0
    rss["peak_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"config": "final-state", "replay": str(replay), "set_size": ms.n, "components": basis.k,
            "n_face_vertices": faces.n_vertices, "test_mean_error_mm": float(err.mean() * 1e3),
            "expected": {"set_size": log["result"]["set_size"], "components": log["result"]["components"]},
            "max_rss_mb": rss["peak_mb"], "rss_mb": rss, "seconds": t, "load": os.getloadavg(),
            "cores": os.cpu_count()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--config", choices=sorted(CONFIGS), action="append", required=True)
    ap.add_argument("--model", type=Path, default=Path("models/ict"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--full-out", type=Path, default=None, help="Package folder of the full run (default under results/).")
    ap.add_argument("--results", type=Path, default=ROOT / "results" / "bench_build_3dmm")
    ap.add_argument("--replay", type=Path, default=None, help="final-state: a finished run's build-3dmm-log.json.")
    args = ap.parse_args()
    args.results.mkdir(parents=True, exist_ok=True)
    for config in args.config:
        if config == "final-state":
            doc = final_state(args.dataset, args.replay, args.model)
            (args.results / f"{config}.json").write_text(json.dumps(doc, indent=1) + "\n")
            print(f"final-state: set {doc['set_size']} (run: {doc['expected']['set_size']}), {doc['components']} components "
                  f"(run: {doc['expected']['components']}), peak RSS {doc['max_rss_mb']:.0f} MB, "
                  f"PCA {doc['seconds']['pca_s']:.1f} s, load {doc['load'][0]:.1f}")
            continue
        out = args.full_out if (config == "full" and args.full_out) else args.results / config / "augmented"
        doc = run(args.dataset, config, out, args.model, args.seed)
        (args.results / f"{config}.json").write_text(json.dumps(doc, indent=1) + "\n")
        r = doc["result"]
        print(f"{config}: {doc['n_generated']} generated, wall {doc['wall_s'] / 60:.1f} min, cpu {doc['cpu_s'] / 60:.1f} min, "
              f"peak RSS {doc['max_rss_mb']:.0f} MB, {r['components']} components, set {r['set_size']}, "
              f"{r['iterations']} iterations, load {doc['load_before'][0]:.1f} -> {doc['load_after'][0]:.1f}")


if __name__ == "__main__":
    main()
