"""Benchmark refine-maps' inference: seconds for the albedo and normal networks on one map.

Target: <= 10 s for a 2048 map on 2 cores (2 BLAS threads; ``--device cuda``: a GPU). The networks are those of a
networks folder (``--networks``), or, without one, freshly initialised networks of the
default architecture with a random last layer (the cost does not depend on the weights);
the face mask is the model's face charts at that resolution. The machine's 2 cores are
shared with other work, so the load average is recorded with the numbers, and the CPU
seconds too: on an idle machine the wall time is about CPU seconds / threads.

    .venv/bin/python scripts/bench_refine_maps.py --resolution 2048 [--networks models/refine] [--repeat 3]

Result: results/bench_refine_maps/<resolution>_t<threads>_<device>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def _networks(args):
    from hifihead.refine import package
    from hifihead.refine.networks import ALBEDO_SPEC, NORMAL_SPEC, Generator

    if args.networks:
        return package.load(args.networks)
    from hifihead.model.package import load as load_model
    from hifihead.texture.regions import face_inside

    torch.manual_seed(0)
    nets = [Generator(ALBEDO_SPEC).eval(), Generator(NORMAL_SPEC).eval()]
    for g in nets:
        torch.nn.init.normal_(g.head.weight, std=1e-3)
    face = face_inside(load_model(ROOT / "models" / "ict"), args.resolution)
    # the band-energy calibration costs what 8 regions cost, whatever they are: 8 stripes of the face
    from hifihead.refine.calibrate import FEATURE_SIGMAS, Calibration

    stripes = (np.arange(args.resolution) * 8 // args.resolution)[:, None].repeat(args.resolution, 1)
    labels = np.where(face, stripes, 255).astype(np.uint8)
    weights = np.zeros((8, len(FEATURE_SIGMAS) + 5))
    weights[:, -1] = np.log(1e-5)
    return package.Networks(nets[0].to_arrays(), nets[1].to_arrays(), face, {"resolution": args.resolution}, labels,
                            Calibration(weights, np.zeros(8)))


def main() -> None:
    from hifihead.refine import infer

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--resolution", type=int, default=2048)
    ap.add_argument("--networks", type=Path, default=None)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--tile", type=int, default=infer.TileSettings.tile)
    ap.add_argument("--overlap", type=int, default=infer.TileSettings.overlap)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu", help="cpu: numpy (refine/forward.py); cuda: torch")
    args = ap.parse_args()
    nets = _networks(args)
    r = nets.resolution
    rng = np.random.default_rng(0)
    albedo = rng.uniform(0.1, 0.6, (r, r, 3)).astype(np.float32)
    normal = np.dstack([rng.normal(0, 0.1, (r, r, 2)), np.ones((r, r))]).astype(np.float32)
    settings = infer.TileSettings(tile=args.tile, overlap=args.overlap, threads=args.threads, device=args.device)
    load_before = os.getloadavg()
    runs = []
    for _ in range(args.repeat):
        t, cpu = time.perf_counter(), time.process_time()
        _, _, stats = infer.refine(nets, albedo, normal, settings)
        runs.append({"total_s": round(time.perf_counter() - t, 3), "cpu_s": round(time.process_time() - cpu, 3), **stats})
    doc = {"resolution": r, "threads": args.threads, "device": args.device, "tile": args.tile, "overlap": args.overlap,
           "networks": str(args.networks) if args.networks else "default architecture, untrained",
           "face_fraction": float(nets.face.mean()), "runs": runs,
           "best_total_s": min(x["total_s"] for x in runs), "best_cpu_s": min(x["cpu_s"] for x in runs),
           "load_average_before": load_before, "load_average_after": os.getloadavg()}
    out = ROOT / "results" / "bench_refine_maps" / f"{r}_t{args.threads}_{args.device}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1) + "\n")
    print(json.dumps({k: doc[k] for k in ("resolution", "threads", "best_total_s", "best_cpu_s", "load_average_before", "load_average_after")}))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
