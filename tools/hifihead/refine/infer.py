"""Tiled inference of the refinement networks on a hi-resolution map.

The map is cut into overlapping tiles (only those touching the face); each tile's residual
is weighted by a window that ramps linearly to ~0 across the overlap at inner tile edges, and
the weighted sum is divided by the summed weights, so neighbouring tiles cross-fade and no
seam remains. Outside the face the fitted maps pass through unchanged (the networks were
trained on the face only); a few-texel feather joins the two.

Networks that read noise (stochastic detail) get one seeded noise map of the whole map
(``detail_noise``), cut with the tiles: the output is deterministic and does not depend on
the tiling beyond the cross-fade.

On the CPU the tiles go through ``forward`` (numpy: no torch import); on a GPU through the
torch module of the same weights (``networks.Generator.from_arrays``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from ..color import srgb_decode, srgb_encode
from ..parallel import blas_threads
from . import calibrate
from .forward import ArrayGenerator
from .package import Networks


NOISE_SEED = 0


def detail_noise(h: int, w: int, channels: int, seed: int = NOISE_SEED) -> np.ndarray:
    """(H, W, channels) float32 N(0, 1): the networks' noise input at inference."""
    return np.random.default_rng(seed).standard_normal((h, w, channels), dtype=np.float32)


@dataclass(frozen=True)
class TileSettings:
    tile: int = 544           # 4 x 4 tiles cover 2048 with 32 texels shared (13 % extra work)
    overlap: int = 32
    threads: int = 2          # BLAS threads on the CPU, torch's intra-op threads on a GPU
    feather_px: float = 4.0
    device: str = "cpu"       # cpu (numpy) or a torch device name (devices.resolve resolves auto)


def tile_starts(length: int, tile: int, overlap: int) -> list[int]:
    """Starts of tiles of size ``tile`` covering [0, length) with at least ``overlap`` shared."""
    if length <= tile:
        return [0]
    n = int(np.ceil((length - overlap) / (tile - overlap)))
    return sorted({int(round(x)) for x in np.linspace(0, length - tile, n)})


def _ramp(tile: int, overlap: int, first: bool, last: bool) -> np.ndarray:
    """1-D weights of one tile axis: ramps over ``overlap`` texels at inner edges, 1 at image edges."""
    x = np.arange(tile, dtype=np.float32)
    up = np.clip((x + 0.5) / overlap, 1e-3, 1) if not first else np.ones(tile, np.float32)
    down = np.clip((tile - x - 0.5) / overlap, 1e-3, 1) if not last else np.ones(tile, np.float32)
    return up * down


def _tile_function(net: ArrayGenerator, s: TileSettings):
    """tile (T, T, C_in + C_noise) -> residual (T, T, C_out) on ``s.device``."""
    if s.device == "cpu":
        return net.residual
    import torch

    from .networks import Generator

    device = torch.device(s.device)
    module = Generator.from_arrays(net).to(device)

    def run(tile: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            t = torch.from_numpy(np.ascontiguousarray(tile.transpose(2, 0, 1)))[None].to(device)
            return module.residual(t)[0].cpu().numpy().transpose(1, 2, 0)
    return run


def tiled_residual(net: ArrayGenerator, x: np.ndarray, face: np.ndarray, s: TileSettings) -> tuple[np.ndarray, int]:
    """Blended residual (H, W, C_out) of ``net`` on x (H, W, C_in + C_noise: condition, then
    noise), over tiles touching ``face``; returns it and the number of tiles run."""
    h, w = face.shape
    tile = min(s.tile, h, w)
    tile -= tile % net.multiple
    out = np.zeros((h, w, net.spec.out_channels), np.float32)
    weight = np.zeros((h, w, 1), np.float32)
    rows, cols = tile_starts(h, tile, s.overlap), tile_starts(w, tile, s.overlap)
    n = 0
    run = _tile_function(net, s)
    for i, r in enumerate(rows):
        for j, c in enumerate(cols):
            if not face[r:r + tile, c:c + tile].any():
                continue
            res = run(x[r:r + tile, c:c + tile])
            win = np.outer(_ramp(tile, s.overlap, i == 0, i == len(rows) - 1),
                           _ramp(tile, s.overlap, j == 0, j == len(cols) - 1))[..., None]
            out[r:r + tile, c:c + tile] += res * win
            weight[r:r + tile, c:c + tile] += win
            n += 1
    return out / np.maximum(weight, 1e-6), n


NORMALS = ("network", "fit")


def refine(nets: Networks, albedo: np.ndarray, normal: np.ndarray,
           settings: TileSettings = TileSettings(), normals: str = "network") -> tuple[np.ndarray, np.ndarray, dict]:
    """Refined (albedo linear (R, R, 3), unit normal (R, R, 3)) float32 and timings/tile counts.

    albedo: fitted linear RGB (R, R, 3); normal: fitted unit tangent-space normals (R, R, 3);
    R must be the networks' resolution (checked by the caller). normals: "network" (the normal
    net on the refined albedo and the fitted normals) or "fit" (the fitted normals pass through).
    """
    if normals not in NORMALS:
        raise ValueError(f"normals must be one of {NORMALS}, not {normals!r}")
    if settings.device != "cpu":
        import torch
        torch.set_num_threads(settings.threads)
    with blas_threads(settings.threads):
        return _refine(nets, albedo, normal, settings, normals)


def _refine(nets: Networks, albedo: np.ndarray, normal: np.ndarray, settings: TileSettings,
            normals: str) -> tuple[np.ndarray, np.ndarray, dict]:
    t0 = time.perf_counter()
    blend = cv2.GaussianBlur(cv2.dilate(nets.face.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(np.float32),
                             (0, 0), settings.feather_px)[..., None]
    active = blend[..., 0] > 1e-3
    fit_a = srgb_encode(albedo).astype(np.float32)
    noise = detail_noise(*active.shape, max(nets.albedo.spec.noise_channels, nets.normal.spec.noise_channels))
    res_a, n_a = tiled_residual(nets.albedo, np.concatenate([fit_a, noise[..., :nets.albedo.spec.noise_channels]], -1),
                                active, settings)
    net_a = np.clip(fit_a + blend * res_a, 0, 1)
    ref_a, report, scale = net_a, None, None
    if nets.calibration is not None:
        # the pore / hair band's amount per region (calibrate.py); off the face the fit stays
        cal, scale, report = calibrate.apply(nets.calibration, fit_a, net_a, nets.labels, nets.resolution / 512)
        ref_a = fit_a + blend * (cal - fit_a)
    t1 = time.perf_counter()
    fit_n = np.asarray(normal, np.float32)
    if normals == "fit":
        ref_n, n_n = fit_n.copy(), 0
    else:
        # the normal net reads the albedo net's own output, as in training
        res_n, n_n = tiled_residual(nets.normal, np.concatenate([net_a, fit_n, noise[..., :nets.normal.spec.noise_channels]], -1),
                                    active, settings)
        ref_n = fit_n + blend * res_n
        ref_n /= np.maximum(np.linalg.norm(ref_n, axis=-1, keepdims=True), 1e-6)
    if scale is not None and normals == "network":
        # onto the unit normals: the net's raw output is not unit length (its loss sees it normalised)
        ref_n = ref_n + blend * calibrate.normal_detail(fit_n, scale, nets.resolution / 1024)
        ref_n /= np.maximum(np.linalg.norm(ref_n, axis=-1, keepdims=True), 1e-6)
    t2 = time.perf_counter()
    stats = {"normals": normals,
             "tiles": {"albedo": n_a, "normal": n_n, "size": min(settings.tile, albedo.shape[0]),
                       "overlap": settings.overlap},
             "seconds": {"albedo": round(t1 - t0, 3), "normal": round(t2 - t1, 3)}}
    if report is not None:
        stats["calibration"] = report
    return srgb_decode(ref_a).astype(np.float32), ref_n.astype(np.float32), stats
