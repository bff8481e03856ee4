"""Head completion against ground truth: the head model (paper: reference back head on B,
and a D-only variant) vs keeping the fitted ICT identity's own B u C.

    .venv/bin/python scripts/eval_complete_head.py --heads data/eval_test/population \
        [--captures results/demo/optimize:data/demo/truth ...] [--head-model models/head]

Population heads (held out from the head model's population): the "fitted face" is the ICT
identity ridge-fitted to the true face region A (as optimize's depth fit would give, without
its noise); captures: optimize's mesh.ply with the capture's ground truth. Per case, mean
vertex error (mm) on B and on C \\ D against the truth, and the largest dihedral angle at
the A / C border (deg), for: 'fitted' (optimize's own B u C), 'paper' (back_weight 1) and
'face-only' (back_weight 0).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from hifihead import artefacts
from hifihead.head import complete
from hifihead.head.model import load as load_head
from hifihead.model import package


def ridge_identity(model, truth: np.ndarray, mask: np.ndarray, ridge: float = 1.0) -> np.ndarray:
    """ICT identity (N, 3) fitted to truth on mask vertices (ridge in mm units)."""
    k = model.identity.shape[0]
    a = np.asarray(model.identity).reshape(k, -1, 3)[:, mask].reshape(k, -1).T * 1e3
    b = (truth[mask] - model.mean[mask]).ravel() * 1e3
    c = np.linalg.solve(a.T @ a + ridge * np.eye(k), a.T @ b)
    return model.shape(c)


def errors(model, head, v: np.ndarray, truth: np.ndarray) -> tuple[float, float, float]:
    r = model.regions
    b = r["back_head_B"] > 0
    c = (r["intermediate_C"] > 0) & ~(r["overlap_D"] > 0)
    e = np.linalg.norm(v - truth, axis=1) * 1e3
    return float(e[b].mean()), float(e[c].mean()), complete.seam_angle_deg(model, v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--heads", type=Path, default=None, help="a head dataset held out from the head model")
    ap.add_argument("--n", type=int, default=5)
    ap.add_argument("--captures", nargs="*", default=[], help="OPTIMIZE:TRUTH pairs")
    ap.add_argument("--model", default="models/ict")
    ap.add_argument("--head-model", default="models/head")
    ap.add_argument("--ridge", type=float, default=3.0)
    args = ap.parse_args()
    model = package.load(args.model)
    head = load_head(args.head_model, model)
    cases = []
    if args.heads:
        doc = artefacts.read_json(args.heads / "dataset.json")
        a = model.regions["face_A"] > 0
        for s in doc["subjects"][:args.n]:
            truth = artefacts.read_ply(args.heads / s["mesh"])["vertices"].astype(np.float64)
            fitted = ridge_identity(model, truth, a)
            fitted[a] = truth[a]                      # the face as fitted: exact on A
            cases.append((f"population {s['path']}", fitted, truth))
    for pair in args.captures:
        opt, truth_dir = pair.split(":")
        fitted = artefacts.read_ply(Path(opt) / "mesh.ply")["vertices"].astype(np.float64)
        truth = artefacts.read_ply(Path(truth_dir) / "mesh.ply")["vertices"].astype(np.float64)
        cases.append((f"capture {opt}", fitted, truth))
    print(f"{'case':44s} {'method':10s} {'B mm':>6s} {'C-D mm':>7s} {'seam deg':>8s}")
    totals: dict[str, list] = {}
    for name, fitted, truth in cases:
        rows = {"fitted": fitted,
                "paper": complete.complete(model, head, fitted, args.ridge, 1.0).vertices,
                "face-only": complete.complete(model, head, fitted, args.ridge, 0.0).vertices}
        for method, v in rows.items():
            e = errors(model, head, v, truth)
            totals.setdefault(method, []).append(e)
            print(f"{name[-44:]:44s} {method:10s} {e[0]:6.2f} {e[1]:7.2f} {e[2]:8.1f}")
        print(f"{'':44s} {'truth':10s} {'':6s} {'':7s} {complete.seam_angle_deg(model, truth):8.1f}")
    for method, es in totals.items():
        m = np.mean(es, axis=0)
        print(f"{'mean over ' + str(len(es)) + ' cases':44s} {method:10s} {m[0]:6.2f} {m[1]:7.2f} {m[2]:8.1f}")


if __name__ == "__main__":
    main()
