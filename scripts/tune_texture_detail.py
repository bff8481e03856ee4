#!/usr/bin/env python
"""Is there correctly placed albedo detail in a finer de-lit unwrap? (texture.detail's gains)

    python scripts/tune_texture_detail.py --eval OUT --captures W --fits F --subjects POP/subjects \
        [--res 512] [--mode swap3] [--save-gains G.json | --gains G.json] HEAD...

OUT is a scripts/eval_texture.py --out whose regional-fit ran WITHOUT the detail transfer
(``--capture-detail 0``, e.g. an evaluation made before it): its albedo_2048.exr is the fit the
variants start from. Per head the views (W/HEAD/views) are de-lit and unwrapped at --res with
optimize's mesh, poses and SH (F/HEAD/optimize; cached under --cache). Prints, per region and
band (differences of Gaussians of sigma 0.5 / 1 / 2 / 4 texels at 1024, sRGB per channel), the
correlation of the fit's and of the unwrap's band with the truth's and their energies (truth =
1), the least-squares gains of the chosen --mode (from all heads; each head is scored with the
gains of the other heads unless --gains is given) and eval_texture.py's face PSNR / detail ratio
/ band PSNR of the combination. Modes (gains of the fit's bands | the unwrap's bands):
full (all fitted), keep (fit 1 | fitted), drop (fit 0 | fitted), drop2 (fit 0 | the two coarser),
drop1 (fit 0 | the coarsest), swap3 (fit 1, 1, 1, 0 | the coarsest: texture.detail with
fine = 1 and no keep), swap3k (as swap3 with the fit's coarsest band's share fitted too).
--scales S...: also score the combination with the gains times S (the "x 2 / x 3" rows).
"""
import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from eval_texture import albedo_metrics, up  # noqa: E402

from hifihead import artefacts  # noqa: E402
from hifihead.color import srgb_decode, srgb_encode  # noqa: E402
from hifihead.model import package  # noqa: E402
from hifihead.texture import bases as tb, delight, regions  # noqa: E402
from hifihead.texture.pipeline import read_global_albedo, resampled  # noqa: E402

SIGMAS = (0.5, 1.0, 2.0, 4.0)    # texels at 1024: bands x-G.5, G.5-G1, G1-G2, G2-G4


def bands(x, scale):
    out, prev = [], x
    for s in SIGMAS:
        g = cv2.GaussianBlur(x, (0, 0), s * scale)
        out.append(prev - g)
        prev = g
    return out


def delit_hi(capture, fits, name, res, model, cache):
    f = cache / f"{name}_delit{res}.npz"
    if f.exists():
        d = np.load(f)
        return d["albedo"], d["covered"]
    views = capture / name / "views"
    opt_dir = fits / name / "optimize"
    opt = json.loads((opt_dir / "optimize.json").read_text())
    vdoc = json.loads((views / "views.json").read_text())
    V = np.asarray(artefacts.read_ply(opt_dir / opt["files"]["mesh"])["vertices"], np.float64)
    ref = resampled(read_global_albedo(opt_dir, opt), res)
    import time; t0 = time.process_time()
    tex = delight.delit_unwrap(views, vdoc, opt, model, V, res, reference=ref, low_sigma=delight.LOW_SIGMA)
    print(f"delit {name} at {res}: {time.process_time() - t0:.1f} CPU s")
    np.savez_compressed(f, albedo=tex.albedo, covered=tex.covered)
    return tex.albedo, tex.covered


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--eval", type=Path, required=True)
    ap.add_argument("--captures", type=Path, required=True)
    ap.add_argument("--fits", type=Path, required=True)
    ap.add_argument("--subjects", type=Path, required=True)
    ap.add_argument("--res", type=int, default=1024)
    ap.add_argument("--gains", type=Path, default=None, help="use these gains instead of fitting (json)")
    ap.add_argument("--save-gains", type=Path, default=None)
    ap.add_argument("--scales", type=float, nargs="*", default=[1.0])
    ap.add_argument("--mode", default="full", choices=["full", "keep", "drop", "drop2", "drop1", "swap3", "swap3k"],
                    help="regional band gains: fitted / fixed 1 / fixed 0")
    ap.add_argument("--cache", type=Path, default=Path("results/tune_texture_detail"))
    ap.add_argument("heads", nargs="+")
    a = ap.parse_args()
    cache = a.cache
    cache.mkdir(parents=True, exist_ok=True)
    bases = tb.load("models/texture")
    model = package.load("models/ict")
    size = bases.hi
    scale = size / 1024
    r = max(1, round(3 * 1.5 * size / 1024))
    data = {}
    for name in a.heads:
        o = a.eval / name
        rf = o / "regional-fit"
        idx = int(name.split("-")[1])
        truth = up(artefacts.read_exr(a.subjects / f"{idx:04d}" / "albedo.exr"), size)
        reg = artefacts.read_exr(rf / "albedo_2048.exr")[..., :3].astype(np.float32)
        weight = cv2.imread(str(rf / "weight_512.png"), cv2.IMREAD_GRAYSCALE)
        mask = (cv2.resize(weight, (size, size), interpolation=cv2.INTER_NEAREST) > 0) & (bases.labels_hi != regions.OUTSIDE)
        dl, cov = delit_hi(a.captures, a.fits, name, a.res, model, cache)
        dl = up(dl, size)
        cov = cv2.resize(cov.astype(np.uint8), (size, size), interpolation=cv2.INTER_NEAREST) > 0
        s_reg = srgb_encode(np.clip(reg, 0, 1)).astype(np.float32)
        s_dl = np.where(cov[..., None], srgb_encode(np.clip(dl, 0, 1)), s_reg).astype(np.float32)
        s_t = srgb_encode(np.clip(truth, 0, 1)).astype(np.float32)
        # the bands' support must not reach past the seen face texels
        inner = cv2.erode((mask & cov).astype(np.uint8), np.ones((2 * r + 1,) * 2, np.uint8)) > 0
        data[name] = dict(truth=truth, reg=reg, mask=mask, inner=inner, Br=bands(s_reg, scale),
                          Bd=bands(s_dl, scale), Bt=bands(s_t, scale), s_reg=s_reg)
    nb = len(SIGMAS)
    print("per band correlation with the truth's band (pooled over heads, sRGB channels), regional | de-lit", a.res)
    for k, reg_name in enumerate(bases.regions):
        line = f"  {reg_name:9s}"
        for b in range(nb):
            xs = [np.concatenate([d["Br"][b][d["inner"] & (bases.labels_hi == k)].ravel() for d in data.values()]),
                  np.concatenate([d["Bd"][b][d["inner"] & (bases.labels_hi == k)].ravel() for d in data.values()])]
            t = np.concatenate([d["Bt"][b][d["inner"] & (bases.labels_hi == k)].ravel() for d in data.values()])
            if len(t) < 100:
                line += "   -"
                continue
            cr = np.corrcoef(xs[0], t)[0, 1]
            cd = np.corrcoef(xs[1], t)[0, 1]
            er = (xs[0] ** 2).mean() / (t ** 2).mean()
            ed = (xs[1] ** 2).mean() / (t ** 2).mean()
            line += f" | b{b} {cr:+.2f} {cd:+.2f} (E {er:.2f} {ed:.2f})"
        print(line)

    def fit_gains(heads):
        g = {}
        for k, reg_name in enumerate(bases.regions):
            A, y = [], []
            for h in heads:
                d = data[h]
                m = d["inner"] & (bases.labels_hi == k)
                if m.sum() < 10:
                    continue
                fixed = {"keep": 1.0, "drop": 0.0, "drop2": 0.0, "drop1": 0.0, "swap3": 0.0, "swap3k": 0.0}.get(a.mode)
                kb = [1.0, 1.0, 1.0, 0.0] if a.mode in ("swap3", "swap3k") else [fixed or 0.0] * nb
                use = {"drop2": range(2, nb), "drop1": range(3, nb), "swap3": range(3, nb), "swap3k": range(3, nb)}.get(a.mode, range(nb))
                regs = [d["Bd"][b][m].ravel() for b in use]
                if a.mode == "swap3k":
                    regs = [d["Br"][3][m].ravel()] + regs
                if fixed is None:
                    regs = [d["Br"][b][m].ravel() for b in range(nb)] + regs
                A.append(np.stack(regs, 1))
                y.append(sum(d["Bt"][b][m].ravel() - kb[b] * d["Br"][b][m].ravel() for b in range(nb)))
            if not A:
                g[reg_name] = [1.0] * nb + [0.0] * nb
                continue
            A, y = np.concatenate(A).astype(np.float64), np.concatenate(y).astype(np.float64)
            G = A.T @ A
            sol = list(np.linalg.solve(G + 1e-6 * np.trace(G) / len(G) * np.eye(len(G)), A.T @ y))
            if a.mode == "drop2":
                sol = [0.0, 0.0] + sol
            if a.mode == "swap3k":
                g[reg_name] = [1.0, 1.0, 1.0, sol[0], 0.0, 0.0, 0.0, sol[1]]
                continue
            if a.mode in ("drop1", "swap3"):
                sol = [0.0, 0.0, 0.0] + sol
            g[reg_name] = sol if fixed is None else (kb if a.mode == "swap3" else [fixed] * nb) + sol
        return g

    allg = fit_gains(list(data)) if a.gains is None else json.loads(a.gains.read_text())
    if a.save_gains:
        a.save_gains.write_text(json.dumps(allg, indent=1))
    print("gains: regional bands", SIGMAS, "| de-lit bands")
    for reg_name, g in allg.items():
        print(f"  {reg_name:9s} " + " ".join(f"{v:5.2f}" for v in g[:nb]) + " | " + " ".join(f"{v:5.2f}" for v in g[nb:]))

    def combine(d, g, s):
        out = d["s_reg"].copy()
        for k, reg_name in enumerate(bases.regions):
            m = bases.labels_hi == k
            gk = g[reg_name]
            for b in range(nb):
                out[m] += (s * gk[b] - 1) * d["Br"][b][m] + s * gk[nb + b] * d["Bd"][b][m]
        return srgb_decode(np.clip(out, 0, 1)).astype(np.float32)

    rows = {}
    for name, d in data.items():
        g = allg if a.gains is not None or len(data) == 1 else fit_gains([h for h in data if h != name])
        res = {"regional": albedo_metrics(d["reg"], d["truth"], d["mask"], bases.labels_hi, size)}
        for s in a.scales:
            res[f"combined x{s}"] = albedo_metrics(combine(d, g, s), d["truth"], d["mask"], bases.labels_hi, size)
        zero = d["s_reg"].copy()
        for b in range(nb):
            zero -= d["Br"][b]
        res["no band"] = albedo_metrics(srgb_decode(np.clip(zero, 0, 1)).astype(np.float32), d["truth"], d["mask"], bases.labels_hi, size)
        rows[name] = res
        print(name, " ".join(f"{k}: {v['face']['psnr_db']:.2f}/{v['face']['detail_ratio']:.2f}/{v['face']['band_psnr_db']:.2f}" for k, v in res.items()))
    print("mean (PSNR / detail ratio / band PSNR):")
    for k in next(iter(rows.values())):
        v = [rows[n][k]["face"] for n in rows]
        print(f"  {k:16s} {np.mean([x['psnr_db'] for x in v]):.2f} {np.mean([x['detail_ratio'] for x in v]):.2f} "
              f"{np.mean([x['band_psnr_db'] for x in v]):.2f}")


if __name__ == "__main__":
    main()
