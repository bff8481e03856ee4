#!/usr/bin/env python
"""How many population heads the PCA albedo model needs: held-out reconstruction error vs N.

    .venv/bin/python scripts/eval_albedo_size.py DATASET [--sizes 10,25,50,100,200]
        [--held-out 30] [--resolution 512] [--model models/ict] [--out results/albedo_size.json]

DATASET: a head dataset (``hifihead synth heads`` output). The last ``--held-out`` subjects
are never used for training; for each N the PCA model of the first N maps (the same
``albedo.model.pca`` that ``hifihead model build-albedo`` runs, N - 1 modes) reconstructs each
held-out map by orthogonal projection (the representation limit of the basis; fit-init's ridge
fit can only do worse). Errors are over the face texels of UV tile 0 (the charts fit-init
fills): RMSE of linear albedo and of 8-bit sRGB values, and the share of the held-out maps'
variance about the mean map that the basis explains.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from hifihead.albedo import model as albedo
from hifihead.color import srgb_encode
from hifihead.fitting.texture_init import texel_layout
from hifihead.model import package
from hifihead.synth.face_uv import face_triangles


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--sizes", default="10,25,50,100,200")
    ap.add_argument("--held-out", type=int, default=30)
    ap.add_argument("--resolution", type=int, default=512)
    ap.add_argument("--model", type=Path, default=Path("models/ict"))
    ap.add_argument("--out", type=Path, default=Path("results/albedo_size.json"))
    a = ap.parse_args()

    paths = albedo.dataset_maps(a.dataset)
    sizes = [int(s) for s in a.sizes.split(",")]
    n_train = len(paths) - a.held_out
    sizes = [s for s in sizes if 2 <= s <= n_train]
    if not sizes:
        raise SystemExit(f"{len(paths)} maps, {a.held_out} held out: no training size fits")
    model = package.load(a.model)
    mask = texel_layout(model.uv, model.triangle_uv, face_triangles(model), a.resolution).mask   # (R, R)
    sel = np.repeat(mask.reshape(-1), 3)                                                           # (R*R*3,)
    t0 = time.perf_counter()
    X = np.stack([albedo.read_map(p, a.resolution).reshape(-1)[sel] for p in paths[: max(sizes)] + paths[n_train:]])
    train, test = X[: max(sizes)], X[max(sizes):]
    print(f"read {len(X)} maps in {time.perf_counter() - t0:.1f} s; {mask.sum()} face texels")

    rows = []
    for n in sizes:
        t1 = time.perf_counter()
        mean, basis, var = albedo.pca(train[:n])                  # basis (K, D): orthogonal rows, squared norm = var
        d = test - mean                                            # (H, D)
        coeff = (d @ basis.T) / var[None].astype(np.float32)          # orthogonal projection
        rec = mean + coeff @ basis
        err = rec - test
        rmse = float(np.sqrt((err ** 2).mean()))
        rmse_mean = float(np.sqrt((d ** 2).mean()))
        s_err = (srgb_encode(np.clip(rec, 0, 1)) - srgb_encode(np.clip(test, 0, 1))) * 255.0
        per_map = np.sqrt((err ** 2).mean(axis=1))
        row = {"n_train": n, "components": int(len(basis)), "rmse_linear": rmse, "rmse_mean_only": rmse_mean,
               "rmse_srgb8": float(np.sqrt((s_err ** 2).mean())),
               "explained_held_out": float(1 - (err ** 2).sum() / (d ** 2).sum()),
               "rmse_linear_per_map_p90": float(np.percentile(per_map, 90)),
               "seconds": time.perf_counter() - t1}
        rows.append(row)
        print(f"N={n:4d}: K={row['components']:4d} RMSE linear {rmse:.4f} (mean map alone {rmse_mean:.4f}), "
              f"sRGB {row['rmse_srgb8']:.2f}/255, explained {100 * row['explained_held_out']:.1f}%")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps({"dataset": str(a.dataset), "n_maps": len(paths), "held_out": a.held_out,
                                 "resolution": a.resolution, "face_texels": int(mask.sum()), "rows": rows}, indent=1))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
