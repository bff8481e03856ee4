#!/usr/bin/env python
"""Per-band vertex errors at the border of face_A, for shape bases and for fits (issue 18).

    python scripts/eval_basis_border.py --captures /tmp/fid/testB --heads 10 \\
        --basis ict=models/ict --basis combined=PKG --fits ict=results/eval_test_merged \\
        --out results/basis_border.json

The test heads' ground truth (CAPTURES/pop5000-NN/truth/mesh.ply) shares the model topology,
so errors are per vertex (no closest points). Bands, on the skin (face and head_neck parts):
face_A; intermediate_C outside face_A within 15 mm of it (the forehead top, temples and under
the jaw a face crop reaches); the rest of intermediate_C.

--basis NAME=PKG: the basis alone. Each truth head, rigidly aligned to the package's mean on
face_A (Kabsch), is fitted on face_A only by ridge least squares (coefficients ~ N(0, 1),
noise sigma 0.1 mm per coordinate), as the depth refinement fits the face; the errors of the
fitted head in every band say how well the basis predicts what it was not fitted to.

--fits NAME=DIR: an eval_fitting.py --out folder: each head's METHOD/mesh_front.ply (METHODS:
opt-basis, optimize).

Error: each truth vertex's distance to the predicted skin surface after a rigid alignment on
face_A (Kabsch on the shared vertices, then 10 ICP steps), mean and p90 per band, averaged
over the heads.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))

from hifihead import artefacts  # noqa: E402
from hifihead.model import package  # noqa: E402
from hifihead.register.surface import Surface  # noqa: E402

NEAR_MM = 15.0
BANDS = ("face_A", "C_within_15mm", "C_beyond_15mm")
METHODS = ("opt-basis", "optimize")
SIGMA_M = 1e-4


def skin_triangles(model) -> np.ndarray:
    """(F, 3) the skin's triangles (face and head_neck parts)."""
    skin_t = np.isin(model.triangle_part, [model.part_names.index(p) for p in ("face", "head_neck")])
    return np.asarray(model.triangles, np.int64)[skin_t]


def bands(model) -> dict[str, np.ndarray]:
    """Band name -> (N,) bool on the skin."""
    on_skin = np.zeros(model.n_vertices, bool)
    on_skin[skin_triangles(model).ravel()] = True
    a = (np.asarray(model.regions["face_A"]) > 0.5) & on_skin
    c = (np.asarray(model.regions["intermediate_C"]) > 0) & on_skin & ~a
    mean = np.asarray(model.mean, np.float64)
    d = cKDTree(mean[a]).query(mean)[0] * 1e3
    return {"face_A": a, "C_within_15mm": c & (d <= NEAR_MM), "C_beyond_15mm": c & (d > NEAR_MM)}


def kabsch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) minimising |R src + t - dst|^2 over rows (n, 3)."""
    ms, md = src.mean(0), dst.mean(0)
    u, _, vt = np.linalg.svd((src - ms).T @ (dst - md))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1, 1, d]) @ u.T
    return r, md - r @ ms


def band_errors(pred: np.ndarray, truth: np.ndarray, triangles: np.ndarray, masks: dict[str, np.ndarray],
                icp: int = 10) -> dict[str, dict]:
    """Per band: distance (mm) of each truth vertex to the predicted skin surface, after a rigid
    alignment of the prediction (N, 3) on face_A: Kabsch on the shared vertices, then ``icp``
    point-to-point steps on closest points (as the scorer's ICP, so that tangential sliding,
    which a surface metric does not see, does not count)."""
    a = masks["face_A"]
    r, t = kabsch(pred[a], truth[a])
    v = pred @ r.T + t
    for _ in range(icp):
        q = Surface(v, triangles).closest(truth[a]).points
        r, t = kabsch(q, truth[a])
        v = v @ r.T + t
    d = Surface(v, triangles).closest(truth).distance * 1e3
    return {k: {"mean": float(d[m].mean()), "p90": float(np.percentile(d[m], 90))} for k, m in masks.items()}


def fit_basis(model, truth: np.ndarray, a: np.ndarray) -> np.ndarray:
    """(N, 3) the basis fitted to ``truth`` (N, 3) on face_A (ridge least squares)."""
    mu = np.asarray(model.mean, np.float64)
    r, t = kabsch(truth[a], mu[a])
    x = truth @ r.T + t
    b = np.asarray(model.identity, np.float64)[:, a].reshape(len(model.identity), -1)
    c = np.linalg.solve(b @ b.T + SIGMA_M ** 2 * np.eye(len(b)), b @ (x - mu)[a].ravel())
    return (mu + np.tensordot(c, np.asarray(model.identity, np.float64), axes=1) - t) @ r


def summarise(per_head: dict[str, dict]) -> dict[str, dict]:
    return {k: {s: float(np.mean([h[k][s] for h in per_head.values()])) for s in ("mean", "p90")} for k in BANDS}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--captures", type=Path, required=True, help="eval_fitting.py --work folder (truth meshes)")
    ap.add_argument("--heads", type=int, default=10)
    ap.add_argument("--seed", type=int, default=5000)
    ap.add_argument("--model", type=Path, default=REPO / "models" / "ict", help="topology and regions")
    ap.add_argument("--basis", action="append", default=[], help="NAME=PACKAGE")
    ap.add_argument("--fits", action="append", default=[], help="NAME=eval_fitting --out folder")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()

    topo = package.load(args.model)
    masks = bands(topo)
    tris = skin_triangles(topo)
    heads = [f"pop{args.seed}-{i:02d}" for i in range(args.heads)]
    truths = {h: artefacts.read_ply(args.captures / h / "truth" / "mesh.ply")["vertices"].astype(np.float64)
              for h in heads}
    out: dict = {"bands": {k: int(m.sum()) for k, m in masks.items()}, "near_mm": NEAR_MM, "heads": heads,
                 "basis": {}, "fits": {}}
    for spec in args.basis:
        name, path = spec.split("=", 1)
        m = package.load(path)
        per = {h: band_errors(fit_basis(m, x, masks["face_A"]), x, tris, masks) for h, x in truths.items()}
        out["basis"][name] = {"package": path, "modes": int(len(m.identity)), "mean_over_heads": summarise(per),
                              "per_head": per}
    for spec in args.fits:
        name, folder = spec.split("=", 1)
        out["fits"][name] = {"folder": folder}
        for method in METHODS:
            per = {}
            for h, x in truths.items():
                p = Path(folder) / h / method / "mesh_front.ply"
                if not p.exists():
                    continue
                per[h] = band_errors(artefacts.read_ply(p)["vertices"].astype(np.float64), x, tris, masks)
            if per:
                out["fits"][name][method] = {"heads": len(per), "mean_over_heads": summarise(per), "per_head": per}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    artefacts.write_json(args.out, out)
    rows = [(f"basis {k}", v["mean_over_heads"]) for k, v in out["basis"].items()]
    rows += [(f"fit {k} {m}", v[m]["mean_over_heads"]) for k, v in out["fits"].items() for m in METHODS if m in v]
    print("| | " + " | ".join(f"{b} mean / p90" for b in BANDS) + " |")
    for label, s in rows:
        print(f"| {label} | " + " | ".join(f"{s[b]['mean']:.3f} / {s[b]['p90']:.3f}" for b in BANDS) + " |")


if __name__ == "__main__":
    main()
