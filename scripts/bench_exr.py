"""EXR writers compared: the OpenEXR binding (``artefacts.write_exr``) and OpenImageIO's.

    python scripts/bench_exr.py [--runs 15]

The maps the pipeline writes: ingest's 640x480 float32 depth (RLE, 240 per capture), a 512 px
float32 RGB map (ZIP: fit-init, optimize, regional-fit's de-lit unwrap) and the 1024 / 2048 px
half RGB maps (ZIP: regional-fit, refine-maps, head-textures). Random smooth content with a
zero background like a depth map's; the writers alternate, run by run, and the medians of
wall and CPU time (this process's user + sys: both libraries run their threads in it) are
printed. Every file is read back (OpenImageIO) and compared with the pixels written.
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
    print(f"| map | OpenImageIO wall / CPU ms | OpenEXR wall / CPU ms |\n|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for name, (data, half, comp) in cases(rng).items():
            a, b = Path(tmp) / "a.exr", Path(tmp) / "b.exr"
            ra, rb = [], []
            for i in range(args.runs):
                pair = [(ra, lambda: oiio_write(a, data, half, comp)),
                        (rb, lambda: artefacts.write_exr(b, data, half=half, compression=comp))]
                for rec, fn in (pair if i % 2 == 0 else pair[::-1]):
                    rec.append(timed(fn))
            want = data.astype(np.float16).astype(np.float32) if half else data
            for p in (a, b):
                assert np.array_equal(artefacts.read_exr(p), want), f"{p.name}: pixels differ ({name})"
            med = [tuple(1e3 * statistics.median(x[k] for x in r) for k in (0, 1)) for r in (ra, rb)]
            print(f"| {name} | {med[0][0]:.1f} / {med[0][1]:.1f} | {med[1][0]:.1f} / {med[1][1]:.1f} |")


if __name__ == "__main__":
    main()
