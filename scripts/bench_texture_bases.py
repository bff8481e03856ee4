"""Benchmark ``hifihead model build-texture-bases``: peak memory, build time, size on disk,
load time and one fit + synthesis with the package.

    .venv/bin/python scripts/bench_texture_bases.py DATASET [--lo 512] [--hi 2048] [--components K]

The build runs as a child process; its peak RSS is the child's ru_maxrss (resource.getrusage).
The target (issue 11): <= 6 GB for 200 heads at 2048. Memory of the streamed build is one
chunk of all heads (texture.bases.CHUNK_BYTES) plus one head's maps and the running mean, so
it grows with heads only through the heads x heads Gram matrices.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--model", default="models/ict")
    ap.add_argument("--lo", type=int, default=512)
    ap.add_argument("--hi", type=int, default=2048)
    ap.add_argument("--components", type=int, default=None)
    ap.add_argument("--out", default="", help="keep the package here (default: a temporary folder)")
    ap.add_argument("--hifihead", default=str(Path(sys.executable).with_name("hifihead")))
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out) if args.out else Path(tmp) / "texture"
        cmd = [args.hifihead, "model", "build-texture-bases", args.dataset, "--out", str(out), "--model", args.model,
               "--lo", str(args.lo), "--hi", str(args.hi)]
        if args.components:
            cmd += ["--components", str(args.components)]
        t = time.perf_counter()
        p = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy())
        wall = time.perf_counter() - t
        if p.returncode != 0:
            sys.exit(f"build failed ({p.returncode}):\n{p.stderr}")
        peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20      # kB -> GiB
        size = sum(f.stat().st_size for f in out.iterdir()) / 2**20
        from hifihead.texture import bases, regional
        from hifihead.texture.pipeline import single_threaded

        t = time.perf_counter()
        b = bases.load(out)
        load_s = time.perf_counter() - t
        lo = np.full((b.lo, b.lo, 3), 0.3, np.float32)
        w = np.ones((b.lo, b.lo), np.float32)
        with single_threaded():                      # as regional-fit runs them
            t = time.perf_counter()
            c = regional.fit_coefficients(b, lo, w)
            fit_s = time.perf_counter() - t
            t = time.perf_counter()
            regional.synthesize(b, c)
            synth_s = time.perf_counter() - t
        print(f"build-texture-bases {args.dataset}: {b.manifest['source']['n_heads']} heads, {args.lo}/{args.hi} px, "
              f"{sum(b.n_components)} modes")
        print(f"  build wall {wall:.1f} s, peak RSS {peak:.2f} GiB")
        print(f"  package {size:.1f} MiB on disk, load {load_s:.3f} s")
        print(f"  fit {fit_s:.2f} s (first, incl. float16 -> float32 of the lo modes), synthesize {synth_s:.2f} s")
        print(f"  load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
