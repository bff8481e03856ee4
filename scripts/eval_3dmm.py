"""The paper's 3DMM evaluation figure, reproduced: fitting error of held-out shapes versus the
number of components for three bases built from the same 200 sources.

  (a) direct PCA of the 200 sources (at most 199 components);
  (b) direct PCA of the augmented set (100,000 generated models): exactly over all of them
      by streaming the generator (--sample-pairs 0; augment/evaluate.py streamed_mirror_pca:
      mirror-symmetric block covariance, syrk accumulation, LAPACK eigen-decomposition), or
      exactly over uniform random samples of model/mirror pairs (sampled_mirror_pca), whose
      convergence with the sample size shows how close they are to the whole set's;
  (c) the stochastic iterative basis (Algorithm 1), read from the built package.

Held-out shapes: fresh population heads (another population seed: no basis saw them) and the
real ffhq-uv head registered onto the model's topology by non-rigid ICP (its residual is
reported). Fitting: rigid alignment (no scale) and least-squares fit with the first k
components, jointly (Kabsch start, 3 Gauss-Newton steps on the pose with the coefficients
eliminated); error: mean per-vertex distance over the face region, mm.

Steps (each output is reused when it exists; --force recomputes):
    .venv/bin/python scripts/eval_3dmm.py --population data/population64 \\
        --held-out data/heldout64_seed1 --iterative models/augmented --out results/eval_3dmm
Outputs: OUT/curves.json, OUT/fitting_error.png, OUT/direct_pca_<models>_of_<n>.npz,
OUT/ffhq_registered.npz and OUT/ffhq_registration.json, and a Markdown table on stdout.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

from hifihead import artefacts  # noqa: E402
from hifihead.augment import build, evaluate, iterative  # noqa: E402
from hifihead.augment import generate as gen  # noqa: E402
from hifihead.model import package  # noqa: E402

KS = (10, 20, 50, 100, 150, 199, 300, 400, 500, 750, 1000, 1500, 2000, 3000)
LABELS = {"sources_pca": ("200-source PCA", "tab:blue"), "iterative": ("stochastic iterative (Alg. 1)", "tab:red"),
          "direct_pca_all": ("direct PCA, whole augmented set", "tab:green")}
FFHQ = ROOT.parent / "shared" / "data" / "ffhq-uv-head-1" / "mesh_head.obj"


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def direct_pca(model, sources: np.ndarray, n_generated: int, seed: int, max_components: int, pairs: int | None,
               path: Path, force: bool) -> tuple[iterative.Basis, dict]:
    """Direct PCA of the augmented set: exact over all models (pairs None), else exact over a
    uniform random sample of that many model/mirror pairs."""
    if path.exists() and not force:
        z = np.load(path)
        return iterative.Basis(z["mean"], z["components"].astype(np.float64), z["sigma"]), json.loads(str(z["summary"]))
    faces, _ = build.face_set(model, sources)
    t0 = time.time()
    state = {"done": 0, "t": t0}

    def models(idx):
        out = gen.generate_batch(faces, idx, seed)
        state["done"] += len(idx)
        if time.time() - state["t"] > 60:
            state["t"] = time.time()
            log(f"direct PCA: {state['done']} models generated")
        return out

    ref = faces.sources.mean(axis=0)
    if pairs is None:
        basis, summary = evaluate.streamed_mirror_pca(models, n_generated, faces.symmetry, ref,
                                                      max_components=max_components)
    else:
        basis, summary = evaluate.sampled_mirror_pca(models, n_generated, pairs, faces.symmetry, ref, seed=seed,
                                                     max_components=max_components)
    summary["seconds"] = time.time() - t0
    summary["generation_seed"] = seed
    log(f"direct PCA ({'all' if pairs is None else 2 * pairs} of {n_generated} models): {basis.k} components, "
        f"{summary['seconds'] / 60:.1f} min")
    path.parent.mkdir(parents=True, exist_ok=True)
    # float32 components on disk (orthonormal to ~1e-7: far below the errors measured)
    np.savez(path, mean=basis.mean, components=basis.components.astype(np.float32), sigma=basis.sigma,
             summary=json.dumps(summary))
    return iterative.Basis(basis.mean, basis.components.astype(np.float32).astype(np.float64), basis.sigma), summary


def register_ffhq(model, face: np.ndarray, out: Path, force: bool) -> tuple[np.ndarray, dict]:
    """The ffhq-uv head on the model's topology: (V, 3) face vertices, metres, and the
    registration's residuals."""
    npz, js = out / "ffhq_registered.npz", out / "ffhq_registration.json"
    if npz.exists() and js.exists() and not force:
        return np.load(npz)["vertices"], json.loads(js.read_text())
    from hifihead.register.nicp import landmarks_on_external_head
    from hifihead.register.surface import Surface
    t0 = time.time()
    lt = landmarks_on_external_head(FFHQ, model, region="face_narrow")
    local = {int(v): i for i, v in enumerate(lt.template_vertices)}
    missing = [int(v) for v in face if int(v) not in local]
    if missing:
        raise SystemExit(f"{len(missing)} face vertices are outside the registered region")
    reg = lt.registered[[local[int(v)] for v in face]]
    from hifihead.register.nicp import load_obj_mesh
    raw, tris = load_obj_mesh(FFHQ)
    head = raw * lt.scale_to_m
    d = Surface(head, tris).closest(reg).distance * 1e3
    doc = {"source": str(FFHQ), "seconds": time.time() - t0, "scale_to_m": lt.scale_to_m,
           "face_vertices": len(face),
           "registered_to_surface_mm": {"mean": float(d.mean()), "median": float(np.median(d)),
                                        "p90": float(np.percentile(d, 90)), "max": float(d.max())},
           "nicp_residuals": lt.residuals}
    out.mkdir(parents=True, exist_ok=True)
    np.savez(npz, vertices=reg)
    js.write_text(json.dumps(doc, indent=1) + "\n")
    log(f"ffhq registered in {doc['seconds']:.0f} s: mean {d.mean():.3f} mm, p90 {np.percentile(d, 90):.3f} mm")
    return reg, doc


def load_heads(folder: Path, n_vertices: int, face: np.ndarray) -> np.ndarray:
    return build.load_sources(build.source_meshes(folder), n_vertices)[:, face]


def plot(curves: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    sets = list(curves)
    fig, axes = plt.subplots(1, len(sets), figsize=(6 * len(sets), 4.5), squeeze=False)
    extra = iter(["tab:green", "tab:olive", "tab:cyan", "tab:purple"])
    colour_of = {}
    for ax, name in zip(axes[0], sets):
        for basis, c in curves[name].items():
            if not isinstance(c, dict):
                continue
            label, colour = LABELS.get(basis, (None, None))
            if label is None:          # direct_pca_<m>: a sample of m models
                label = f"direct PCA, {int(basis.rsplit('_', 1)[1]):,} sampled models"
            colour = colour or colour_of.setdefault(basis, next(extra))
            ks = sorted(int(k) for k in c)
            m = np.array([c[str(k)]["mean_mm"] for k in ks])
            s = np.array([c[str(k)]["std_mm"] for k in ks])
            ax.plot(ks, m, "o-", color=colour, label=label, ms=3)
            ax.fill_between(ks, m - s, m + s, color=colour, alpha=0.12)
        ax.set_xscale("log")
        ax.set_xlabel("number of components")
        ax.set_ylabel("mean fitting error over the face, mm")
        ax.set_title(name)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def table(curves: dict) -> str:
    ks = sorted({int(k) for c in curves.values() for b in c.values() if isinstance(b, dict) for k in b})
    lines = []
    for name, c in curves.items():
        lines.append(f"\n**{name}** (mean fitting error over the face, mm; shapes: {c['_n']})\n")
        lines.append("| basis | " + " | ".join(str(k) for k in ks) + " |")
        lines.append("|---|" + "---:|" * len(ks))
        for basis in [b for b in c if isinstance(c[b], dict)]:
            row = [f"{c[basis][str(k)]['mean_mm']:.3f}" if str(k) in c[basis] else "" for k in ks]
            lines.append(f"| {basis} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--population", type=Path, required=True, help="The 200 sources (synth heads output).")
    ap.add_argument("--held-out", type=Path, required=True, help="Fresh heads of another population seed.")
    ap.add_argument("--iterative", type=Path, required=True, help="The build-3dmm package (Algorithm 1's basis).")
    ap.add_argument("--model", type=Path, default=ROOT / "models" / "ict")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "eval_3dmm")
    ap.add_argument("--n-generated", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=0, help="Generation seed (the build's).")
    ap.add_argument("--max-components", type=int, default=3000, help="Direct PCA components kept.")
    ap.add_argument("--sample-pairs", type=int, nargs="*", default=[4000, 8000],
                    help="Direct PCA of random samples of this many model/mirror pairs (0: all models, exactly).")
    ap.add_argument("--only", choices=["direct-pca", "ffhq"], default=None, help="Run one step only.")
    ap.add_argument("--force", action="store_true")
    ap.add_argument("--replot", action="store_true", help="Redraw OUT/fitting_error.png and the table from OUT/curves.json.")
    args = ap.parse_args()
    if args.replot:
        curves = json.loads((args.out / "curves.json").read_text())["curves"]
        plot(curves, args.out / "fitting_error.png")
        print(table(curves))
        return

    model = package.load(args.model)
    face = np.flatnonzero(model.regions[build.FACE_REGION] > 0.5)
    sources = build.load_sources(build.source_meshes(args.population), model.n_vertices)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.only in (None, "ffhq"):
        ffhq, reg_doc = register_ffhq(model, face, args.out, args.force)
    directs, direct_docs = {}, {}
    if args.only in (None, "direct-pca"):
        for pairs in args.sample_pairs:
            name = "direct_pca_all" if pairs == 0 else f"direct_pca_{2 * pairs}"
            directs[name], direct_docs[name] = direct_pca(
                model, sources, args.n_generated, args.seed, args.max_components, pairs or None,
                args.out / f"{name}_of_{args.n_generated}.npz", args.force)
    if args.only:
        return

    faces, _ = build.face_set(model, sources)
    bases = {"sources_pca": iterative.pca_sources(faces.sources, variance=1.0), **directs,
             "iterative": evaluate.basis_from_package(package.load(args.iterative), face)}
    held = load_heads(args.held_out, model.n_vertices, face)
    shape_sets = {f"population heads, seed {json.loads((args.held_out / 'dataset.json').read_text())['seed']}": held,
                  "ffhq-uv head (NICP-registered)": ffhq[None]}
    curves: dict = {}
    for name, shapes in shape_sets.items():
        curves[name] = {"_n": len(shapes)}
        for bname, basis in bases.items():
            t0 = time.time()
            ks = sorted({k for k in KS if k <= basis.k} | {basis.k})          # and all of its components
            curves[name][bname] = {str(k): v for k, v in evaluate.error_curve(basis, shapes, ks).items()}
            log(f"{name} / {bname} ({basis.k} components): {time.time() - t0:.0f} s")
    doc = {"protocol": "joint rigid alignment (rotation + translation, no scale) and least-squares fit with "
                       "the first k components (Kabsch start, 3 Gauss-Newton pose steps with the coefficients "
                       "eliminated); error = per-vertex distance, mean over the face "
                       f"region ({build.FACE_REGION}, {len(face)} vertices), mm; mean and std over the shapes",
           "sources": str(args.population), "n_sources": len(sources), "held_out": str(args.held_out),
           "iterative_package": str(args.iterative), "n_generated": args.n_generated,
           "components": {b: v.k for b, v in bases.items()},
           "direct_pca": direct_docs, "ffhq_registration": reg_doc, "curves": curves}
    (args.out / "curves.json").write_text(json.dumps(doc, indent=1) + "\n")
    plot({k: v for k, v in curves.items()}, args.out / "fitting_error.png")
    print(table(curves))
    log(f"wrote {args.out / 'curves.json'} and {args.out / 'fitting_error.png'}")


if __name__ == "__main__":
    main()
