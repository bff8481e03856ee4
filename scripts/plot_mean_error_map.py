#!/usr/bin/env python
"""Mean per-vertex error over the heads of one or more fitting-evaluation runs, side by side.

    python scripts/plot_mean_error_map.py --run "ICT=results/eval_test_ict" \\
        --run "combined=results/eval_test_final" --out docs/images/test-error-maps.png [--vmax 1.0]

Each run is an ``eval_fitting.py --out`` folder: ``<head>/scores/optimize/error_map.ply``
(``hifihead score geometry``'s per-GT-vertex errors after ICP). The population heads share the
model's topology, so vertex i is the same place on every head and the errors average by id.
The panel title gives the mean over vertices and heads.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))

from hifihead import artefacts  # noqa: E402
from hifihead.score.render import error_map_image  # noqa: E402

PLY_TYPES = {"float": "<f4", "float32": "<f4", "double": "<f8", "uchar": "u1", "uint8": "u1", "int": "<i4",
             "int32": "<i4", "uint": "<u4"}


def read_error_map(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xyz (N, 3), faces (F, 3), error_mm (N,)) of a binary little-endian error_map.ply."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    n_vertex = n_face = 0
    props: list[tuple[str, str]] = []
    element = None
    for line in data[:end].decode("ascii").splitlines():
        w = line.split()
        if w[:1] == ["element"]:
            element = w[1]
            if element == "vertex":
                n_vertex = int(w[2])
            elif element == "face":
                n_face = int(w[2])
        elif w[:1] == ["property"] and element == "vertex":
            props.append((w[-1], PLY_TYPES[w[1]]))
    vdt = np.dtype(props)
    v = np.frombuffer(data, vdt, n_vertex, end)
    fdt = np.dtype([("n", "u1"), ("i", "<i4", 3)])
    f = np.frombuffer(data, fdt, n_face, end + n_vertex * vdt.itemsize)
    return np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64), f["i"].astype(np.int64), \
        v["error_mm"].astype(np.float64)


def mean_errors(run: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(xyz of the first head, faces, per-vertex mean error (N,), number of heads) of a run."""
    maps = sorted(run.glob("*/scores/optimize/error_map.ply"))
    if not maps:
        raise SystemExit(f"error: {run}: no <head>/scores/optimize/error_map.ply")
    xyz, faces, _ = read_error_map(maps[0])
    errors = np.stack([read_error_map(p)[2] for p in maps])
    return xyz, faces, errors.mean(axis=0), len(maps)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", action="append", required=True, metavar="LABEL=FOLDER")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--vmax", type=float, default=1.0, help="top of the colour scale (mm)")
    a = ap.parse_args()
    panels, xyz, faces = [], None, None
    for spec in a.run:
        label, _, folder = spec.partition("=")
        x, f, e, n = mean_errors(Path(folder))
        xyz, faces = (x, f) if xyz is None else (xyz, faces)
        panels.append((f"{label}\nmean {e.mean():.3f} mm, {n} heads", e))
    img = error_map_image(xyz, faces, panels, vmin=0.0, vmax=a.vmax, label="mean error after ICP (mm)")
    artefacts.write_image(a.out, img)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
