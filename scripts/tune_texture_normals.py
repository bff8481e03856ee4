#!/usr/bin/env python
"""What normal map the regional fit can place (texture.detail.smooth_normals' sigma).

    python scripts/tune_texture_normals.py OUT POP/subjects HEAD... [--gains G.json | --apply G.json]

OUT: a scripts/eval_texture.py --out (its HEAD/regional-fit/coefficients.npz and weight map);
the normal maps are re-synthesised from the coefficients, so the stage's own smoothing does
not matter. Mean angular error over the face texels some view saw, per head and mean, of:
flat (0, 0, 1); the fit's synthesis; the bases' mean (coefficients 0); the fit's and the mean's
Gaussian low-pass (sigma in texels at 1024); a per-region shrinkage: least-squares gains of
the mean's and the modes' part in 5 bands (differences of Gaussians of sigma 1, 2, 4, 8 texels
at 1024 and the rest) for the truth's tangent xy, from all heads (shrunk-all) and each head
from the others' (shrunk-loo), or the gains of --apply (tuned elsewhere).
"""
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from hifihead import artefacts
from hifihead.texture import bases as tb, regional, regions

SIGMAS = (1.0, 2.0, 4.0, 8.0)     # texels at 1024


def bands(x, sigmas, scale):
    """(H, W, C) -> list of bands [x - G1, G1 - G2, ..., G_last]."""
    out, prev = [], x
    for s in sigmas:
        g = cv2.GaussianBlur(x, (0, 0), s * scale)
        out.append(prev - g)
        prev = g
    out.append(prev)
    return out


def ang(p, t, m):
    p = p / np.linalg.norm(p, axis=-1, keepdims=True)
    t = t / np.linalg.norm(t, axis=-1, keepdims=True)
    return float(np.degrees(np.arccos(np.clip((p * t).sum(-1), -1, 1)))[m].mean())


def from_xy(xy):
    z = np.sqrt(np.clip(1 - (xy ** 2).sum(-1), 0.01, 1))
    return np.dstack([xy, z])


def head_data(bases, eval_dir, subjects, name):
    o = Path(eval_dir) / name
    rf = o / "regional-fit"
    size = bases.hi
    coeffs = dict(np.load(rf / "coefficients.npz"))
    zeros = {k: np.zeros_like(v) for k, v in coeffs.items()}
    _, nf = regional.synthesize(bases, coeffs, feather=0.0)
    _, nm = regional.synthesize(bases, zeros, feather=0.0)
    idx = int(name.split("-")[1])
    truth = tb.read_normal(Path(subjects) / f"{idx:04d}" / "normal.exr", size)
    weight = cv2.imread(str(rf / "weight_512.png"), cv2.IMREAD_GRAYSCALE)
    mask = (cv2.resize(weight, (size, size), interpolation=cv2.INTER_NEAREST) > 0) & (bases.labels_hi != regions.OUTSIDE)
    return nf, nm, truth, mask


def regressors(nf, nm, scale):
    dm = nm[..., :2]
    dc = nf[..., :2] - nm[..., :2]
    return bands(np.ascontiguousarray(dm), SIGMAS, scale) + bands(np.ascontiguousarray(dc), SIGMAS, scale)


def main():
    args = sys.argv[1:]
    gains_out = None
    apply = None
    if "--apply" in args:
        i = args.index("--apply"); apply = json.loads(Path(args[i + 1]).read_text())["gains"]; del args[i:i + 2]
    if "--gains" in args:
        i = args.index("--gains"); gains_out = args[i + 1]; del args[i:i + 2]
    eval_dir, subjects, *names = args
    bases = tb.load("models/texture")
    scale = bases.hi / 1024
    R = len(SIGMAS) + 1
    stats = {}
    per_head = {}
    for name in names:
        nf, nm, truth, mask = head_data(bases, eval_dir, subjects, name)
        X = regressors(nf, nm, scale)
        t = truth[..., :2]
        per_head[name] = (nf, nm, truth, mask, X)
        for k, reg in enumerate(bases.regions):
            m = mask & (bases.labels_hi == k)
            A = np.stack([x[m].ravel() for x in X], 1).astype(np.float64)   # (n*2, 2R)
            y = t[m].ravel().astype(np.float64)
            G, b = A.T @ A, A.T @ y
            g0, b0 = stats.get((name, reg), (0, 0))
            stats[(name, reg)] = (G, b)
    # gains from all heads, and leave-one-out
    def solve(heads, reg, lam=1e-9):
        G = sum(stats[(h, reg)][0] for h in heads)
        b = sum(stats[(h, reg)][1] for h in heads)
        return np.linalg.solve(G + lam * np.trace(G) / len(G) * np.eye(len(G)), b)
    allg = {reg: solve(names, reg) for reg in bases.regions} if apply is None else {r: np.array(v) for r, v in apply.items()}
    print("gains (all heads): mean bands", SIGMAS, "+low | mode bands")
    for reg in bases.regions:
        g = allg[reg]
        print(f"  {reg:9s} mean " + " ".join(f"{v:5.2f}" for v in g[:R]) + " | mode " + " ".join(f"{v:5.2f}" for v in g[R:]))
    rows = {"flat": [], "regional": [], "mean": [], "shrunk-all": [], "shrunk-loo": []}
    for s in (2, 4, 6, 8, 12, 16):
        rows[f"fit lowpass {s}"] = []
        rows[f"mean lowpass {s}"] = []
    for name in names:
        nf, nm, truth, mask, X = per_head[name]
        flat = np.dstack([np.zeros(nf.shape[:2] + (2,), np.float32), np.ones(nf.shape[:2], np.float32)])
        rows["flat"].append(ang(flat, truth, mask))
        rows["regional"].append(ang(nf, truth, mask))
        rows["mean"].append(ang(nm, truth, mask))
        for s in (2, 4, 6, 8, 12, 16):
            rows[f"fit lowpass {s}"].append(ang(cv2.GaussianBlur(nf, (0, 0), s * scale), truth, mask))
            rows[f"mean lowpass {s}"].append(ang(cv2.GaussianBlur(nm, (0, 0), s * scale), truth, mask))
        for row, heads in (("shrunk-all", names), ("shrunk-loo", [h for h in names if h != name] or names)):
            xy = np.zeros(nf.shape[:2] + (2,), np.float32)
            for k, reg in enumerate(bases.regions):
                g = allg[reg] if (apply is not None or row == "shrunk-all") else solve(heads, reg)
                m = bases.labels_hi == k
                xy[m] = sum(gi * x[m] for gi, x in zip(g, X))
            rows[row].append(ang(from_xy(xy), truth, mask))
    for r, v in rows.items():
        print(f"{r:12s} mean {np.mean(v):.4f}  per head " + " ".join(f"{x:.3f}" for x in v))
    if gains_out:
        Path(gains_out).write_text(json.dumps({"sigmas": SIGMAS, "gains": {r: list(map(float, g)) for r, g in allg.items()}}, indent=1))


if __name__ == "__main__":
    main()
