"""Time the identity network (SFace in torch) on one 112x112 face: load, forward,
forward+backward (gradient to the image), with 1 and 2 torch threads; best of N runs.

    .venv/bin/python scripts/bench_identity.py [--runs 10] [--batch 1]
"""

from __future__ import annotations

import argparse
import time

import torch


def best(fn, runs: int) -> float:
    fn()                                   # warm-up (allocator, oneDNN primitive cache)
    ts = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return min(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--batch", type=int, default=1)
    args = ap.parse_args()

    t = time.perf_counter()
    from hifihead.identity import cosine, load_network
    t_import = time.perf_counter() - t
    t = time.perf_counter()
    net = load_network("sface")
    t_load = time.perf_counter() - t
    print(f"import {t_import * 1e3:.0f} ms, load_network('sface') {t_load * 1e3:.0f} ms")

    g = torch.Generator().manual_seed(0)
    x = torch.rand(args.batch, 3, net.input_size, net.input_size, generator=g)
    with torch.no_grad():
        target = net.embed(torch.rand(args.batch, 3, net.input_size, net.input_size, generator=g))

    def fwd():
        with torch.no_grad():
            net.embed(x)

    def fwd_bwd():
        xi = x.clone().requires_grad_(True)
        (1 - cosine(net.embed(xi), target)).sum().backward()

    for threads in (1, 2):
        torch.set_num_threads(threads)
        f = best(fwd, args.runs)
        fb = best(fwd_bwd, args.runs)
        print(f"threads={threads} batch={args.batch}: forward {f * 1e3:.1f} ms, forward+backward {fb * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
