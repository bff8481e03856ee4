"""Frontal renderings of per-vertex scalar maps on a mesh (the paper's error-map figure).

Orthographic projection onto a face-aligned frame's (x, y) plane, drawn with matplotlib
(Agg, no display): triangles are painted back to front by mean depth (painter's algorithm),
each with the mean of its corners' values (or grey Lambert shading).
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402
import numpy as np  # noqa: E402

# The error colour map: fixed scale so maps of different runs compare by eye.
CMAP = "turbo"
VMIN_MM, VMAX_MM = 0.0, 5.0


def colours(values_mm: np.ndarray, vmin: float = VMIN_MM, vmax: float = VMAX_MM, cmap: str = CMAP) -> np.ndarray:
    """RGB uint8 (M, 3) for values (M,) on a fixed colour scale; beyond the ends they clip."""
    t = np.clip((np.asarray(values_mm, np.float64) - vmin) / (vmax - vmin), 0, 1)
    return (plt.get_cmap(cmap)(t)[:, :3] * 255 + 0.5).astype(np.uint8)


def _draw(ax, xyz: np.ndarray, triangles: np.ndarray, values: np.ndarray | None, vmin: float, vmax: float, cmap: str):
    """Values per vertex (N,) on a colour map, or None for grey Lambert shading."""
    tri = np.asarray(triangles, np.int64)
    p = xyz[tri]                                            # (F, 3, 3)
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    # no culling (the winding of an arbitrary mesh is not trusted): painting every triangle
    # back to front leaves the nearest surface visible
    order = np.argsort(p[:, :, 2].mean(axis=1))            # far first
    polys = p[order][:, :, :2]
    if values is None:
        shade = np.abs(n[order, 2]) / np.maximum(np.linalg.norm(n[order], axis=1), 1e-30)
        grey = (0.15 + 0.8 * shade)[:, None] * np.ones(3)
        pc = PolyCollection(polys, facecolors=grey, edgecolors="face", linewidths=0.2)
    else:
        vals = values[tri[order]].mean(axis=1)
        pc = PolyCollection(polys, array=vals, cmap=cmap, edgecolors="face", linewidths=0.2)
        pc.set_clim(vmin, vmax)
    ax.add_collection(pc)
    lo, hi = xyz[:, :2].min(axis=0), xyz[:, :2].max(axis=0)
    pad = 0.03 * (hi - lo).max()
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.set_axis_off()
    return pc


def error_map_image(xyz_frontal: np.ndarray, triangles: np.ndarray, panels: list[tuple[str, np.ndarray]],
                  vmin: float = VMIN_MM, vmax: float = VMAX_MM, cmap: str = CMAP,
                  label: str = "mm", points: np.ndarray | None = None) -> np.ndarray:
    """RGB image (H, W, 3) uint8: one frontal panel per (title, per-vertex values (N,)) with a shared colour bar.

    xyz_frontal: (N, 3) vertices already in the viewing frame (x right on screen, y up, z
    towards the viewer); triangles: (F, 3); points: optional (K, 3) markers (e.g. landmarks),
    same frame, drawn on top.
    """
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels) + 0.8, 5.0), squeeze=False)
    pc = None
    for ax, (title, values) in zip(axes[0], panels):
        pc = _draw(ax, np.asarray(xyz_frontal, np.float64), triangles, np.asarray(values, np.float64), vmin, vmax, cmap)
        if points is not None:
            ax.scatter(points[:, 0], points[:, 1], s=9, c="white", edgecolors="black", linewidths=0.5, zorder=5)
        ax.set_title(title, fontsize=10)
    fig.colorbar(pc, ax=axes[0].tolist(), fraction=0.04, pad=0.02, label=label)
    return _rgb(fig)


def shaded_image(xyz_frontal: np.ndarray, triangles: np.ndarray, points: np.ndarray | None = None,
               title: str = "", numbers: bool = False) -> np.ndarray:
    """RGB image (H, W, 3) uint8: grey-shaded frontal view of a mesh (N, 3) / (F, 3) with optional markers (K, 3)."""
    fig, ax = plt.subplots(figsize=(7, 8))
    _draw(ax, np.asarray(xyz_frontal, np.float64), triangles, None, 0, 1, CMAP)
    if points is not None:
        ax.scatter(points[:, 0], points[:, 1], s=12, c="red", edgecolors="white", linewidths=0.4, zorder=5)
        if numbers:
            for i, (x, y) in enumerate(points[:, :2]):
                ax.annotate(str(i), (x, y), fontsize=5, color="yellow", xytext=(2, 2), textcoords="offset points")
    ax.set_title(title, fontsize=9)
    return _rgb(fig)


def _rgb(fig) -> np.ndarray:
    fig.set_dpi(110)
    fig.canvas.draw()
    rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return rgb
