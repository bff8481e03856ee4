"""EXR writers compared: the OpenEXR binding (``artefacts.write_exr``) and OpenImageIO's.

    python scripts/bench_exr.py [--runs 15]

The maps the pipeline writes: ingest's 640x480 float32 depth (RLE, 240 per capture), a 512 px
float32 RGB map (ZIP: fit-init, optimize, regional-fit's de-lit unwrap) and the 1024 / 2048 px
half RGB maps (ZIP: regional-fit, refine-maps, head-textures). Random smooth content with a
zero background like a depth map's; the writers alternate, run by run, and the medians of
wall and CPU time (this process's user + sys: both libraries run their threads in it) are
printed. A third column is ``write_exr`` with the other choice of OpenEXR's thread pool
(``artefacts._exr_threads``: two threads for maps of 2^19 values and more, none below; here
the reverse). Every file is read back (OpenImageIO) and compared with the pixels written.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))
from hifihead import artefacts  # noqa: E402


def oiio_write(path: Path, data: np.ndarray, half: bool, compression: str) -> None:
    """OpenImageIO's EXR writer, as artefacts.write_exr used it before."""
    h, w = data.shape[:2]
    c = 1 if data.ndim == 2 else data.shape[2]
    spec = oiio.ImageSpec(w, h, c, oiio.HALF if half else oiio.FLOAT)
    spec.channelnames = ("Y",) if c == 1 else ("R", "G", "B", "A")[:c]
    spec.attribute("compression", compression)
    spec.attribute("DateTime", "")
    out = oiio.ImageOutput.create(str(path))
    if out is None or not out.open(str(path), spec):
        raise RuntimeError(oiio.geterror())
    ok = out.write_image(np.ascontiguousarray(data, np.float32).reshape(h, w, c))
    if not (out.close() and ok):
        raise RuntimeError(oiio.geterror())


def cases(rng: np.random.Generator) -> dict[str, tuple[np.ndarray, bool, str]]:
    yy, xx = np.mgrid[0:480, 0:640]
    face = ((yy - 240) / 200.0) ** 2 + ((xx - 320) / 150.0) ** 2 < 1
    depth = np.where(face, 0.45 + 0.02 * np.cos(xx / 40.0) * np.sin(yy / 30.0)
                     + rng.normal(0, 2e-4, face.shape), 0).astype(np.float32)

    def rgb(n):
        base = rng.random((n // 64, n // 64, 3)).astype(np.float32)
        return np.repeat(np.repeat(base, 64, 0), 64, 1) * 0.6 + rng.random((n, n, 3)).astype(np.float32) * 0.1

    return {"depth 640x480 float RLE": (depth, False, "rle"), "512 px float RGB ZIP": (rgb(512), False, "zip"),
            "1024 px half RGB ZIP": (rgb(1024), True, "zip"), "2048 px half RGB ZIP": (rgb(2048), True, "zip")}


def timed(fn) -> tuple[float, float]:
    t, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t, time.process_time() - c


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=15)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    rule = artefacts._exr_threads

    def other_pool(path: Path, data: np.ndarray, half: bool, comp: str) -> None:
        artefacts._exr_threads = lambda values: 0 if rule(values) else 2
        try:
            artefacts.write_exr(path, data, half=half, compression=comp)
        finally:
            artefacts._exr_threads = rule

    print("| map | OpenImageIO wall / CPU ms | OpenEXR wall / CPU ms | OpenEXR, the other pool choice |\n"
          "|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for name, (data, half, comp) in cases(rng).items():
            files = [Path(tmp) / f"{k}.exr" for k in "abc"]
            writers = [lambda p: oiio_write(p, data, half, comp),
                       lambda p: artefacts.write_exr(p, data, half=half, compression=comp),
                       lambda p: other_pool(p, data, half, comp)]
            records: list[list[tuple[float, float]]] = [[], [], []]
            for i in range(args.runs):
                order = range(3) if i % 2 == 0 else range(2, -1, -1)
                for k in order:
                    records[k].append(timed(lambda: writers[k](files[k])))
            want = data.astype(np.float16).astype(np.float32) if half else data
            for p in files:
                assert np.array_equal(artefacts.read_exr(p), want), f"{p.name}: pixels differ ({name})"
            med = [tuple(1e3 * statistics.median(x[j] for x in r) for j in (0, 1)) for r in records]
            print(f"| {name} | " + " | ".join(f"{w:.1f} / {c:.1f}" for w, c in med) + " |")


if __name__ == "__main__":
    main()
