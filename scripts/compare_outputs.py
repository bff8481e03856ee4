"""Are two runs' stage folders the same? (the check behind a speed change: same outputs)

    python scripts/compare_outputs.py BEFORE AFTER [--stages capture views ...]

BEFORE and AFTER are results folders of one capture (e.g. results/demo and another tree's),
each holding stage folders (capture, views, fit-init, ...). Every file of every stage folder
present in both is compared, in this order of strictness:

- bytes: identical files;
- JSON: equal documents once what differs between runs by nature is removed (``timings*``,
  ``inputs``, and the two trees' paths in strings);
- pixels: EXR, PNG and JPEG files whose decoded pixels are identical (an encoder setting
  such as the EXR compression changes the bytes, not the image);
- numbers: .npy/.npz arrays, PLY vertex positions: identical values.

Anything else is reported as different, with the largest difference for arrays. Exit status
1 when a file differs or exists on one side only.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

VOLATILE = {"timings", "inputs", "timing", "started", "finished", "host"}


def _clean(doc, roots: tuple[str, ...]):
    """A JSON document without run-specific values (timings, inputs, the trees' paths)."""
    if isinstance(doc, dict):
        return {k: _clean(v, roots) for k, v in doc.items() if k not in VOLATILE and not k.startswith("timings")}
    if isinstance(doc, list):
        return [_clean(v, roots) for v in doc]
    if isinstance(doc, str):
        for r in roots:
            doc = doc.replace(r, "<root>")
    return doc


def _pixels(path: Path) -> np.ndarray:
    from hifihead import artefacts
    return artefacts.read_exr(path) if path.suffix == ".exr" else artefacts.read_image(path)


def _arrays(path: Path) -> dict[str, np.ndarray]:
    if path.suffix == ".npy":
        return {"": np.load(path)}
    if path.suffix == ".npz":
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    from hifihead import artefacts
    mesh = artefacts.read_ply(path)
    return {k: np.asarray(v) for k, v in mesh.items() if v is not None}


def compare_file(a: Path, b: Path, roots: tuple[str, ...]) -> tuple[str, str | None]:
    """(how it matched, None) or (kind, what differs)."""
    if a.read_bytes() == b.read_bytes():
        return "bytes", None
    suffix = a.suffix.lower()
    if suffix == ".json":
        ja, jb = (_clean(json.loads(p.read_text()), roots) for p in (a, b))
        return ("json", None) if ja == jb else ("json", "documents differ beyond timings and paths")
    if suffix in (".exr", ".png", ".jpg", ".jpeg"):
        pa, pb = _pixels(a), _pixels(b)
        if pa.shape == pb.shape and np.array_equal(pa, pb, equal_nan=True):
            return "pixels", None
        diff = np.nanmax(np.abs(pa.astype(np.float64) - pb.astype(np.float64))) if pa.shape == pb.shape else "shape"
        return "pixels", f"pixels differ (max |diff| {diff})"
    if suffix in (".npy", ".npz", ".ply"):
        xa, xb = _arrays(a), _arrays(b)
        if xa.keys() == xb.keys() and all(xa[k].shape == xb[k].shape and np.array_equal(xa[k], xb[k]) for k in xa):
            return "numbers", None
        return "numbers", "arrays differ"
    return "bytes", "bytes differ"


def compare_trees(before: Path, after: Path, stages: list[str] | None) -> int:
    roots = tuple(sorted({str(before.resolve()), str(after.resolve()), str(before), str(after)}, key=len, reverse=True))
    names = stages or sorted(p.name for p in before.iterdir() if p.is_dir() and (after / p.name).is_dir())
    bad = 0
    for name in names:
        fa = {p.relative_to(before / name) for p in (before / name).rglob("*") if p.is_file()}
        fb = {p.relative_to(after / name) for p in (after / name).rglob("*") if p.is_file()}
        fa = {p for p in fa if not p.name.startswith(".snakemake")}
        fb = {p for p in fb if not p.name.startswith(".snakemake")}
        counts: dict[str, int] = {}
        for rel in sorted(fa ^ fb):
            print(f"{name}/{rel}: only in {'BEFORE' if rel in fa else 'AFTER'}")
            bad += 1
        for rel in sorted(fa & fb):
            how, problem = compare_file(before / name / rel, after / name / rel, roots)
            if problem:
                print(f"{name}/{rel}: {problem}")
                bad += 1
            else:
                counts[how] = counts.get(how, 0) + 1
        print(f"{name}: {len(fa & fb)} files in both; same: "
              + ", ".join(f"{n} by {how}" for how, n in sorted(counts.items())), flush=True)
    print("all the same" if not bad else f"{bad} differences")
    return 1 if bad else 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    ap.add_argument("--stages", nargs="+", help="stage folder names (default: all present in both)")
    a = ap.parse_args()
    sys.exit(compare_trees(a.before, a.after, a.stages))


if __name__ == "__main__":
    main()
