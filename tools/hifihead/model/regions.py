"""Named vertex regions of the ICT topology, derived from its parts and the 68 landmarks.

Every region is a per-vertex weight in [0, 1] (N,). Head-completion regions are hard (0/1);
the regions that 3DMM augmentation swaps between heads (nose, mouth, eyes) are 1 inside and
fall smoothly to 0 across a border band, so a swapped region blends in without a seam.
"""

from __future__ import annotations

import numpy as np

from .topology import convex_hull_2d, polygon_distance, ring_distance, smooth_falloff, vertex_adjacency

# Width of the A/C overlap (D), in edge rings of the mesh inside the narrow face.
OVERLAP_RINGS = 4

# Landmark groups (Multi-PIE 68 indices) that outline each swappable region in the frontal
# (x, y) projection, with the margin (m) added outside their convex hull and the blend band.
SWAP_REGIONS = {
    "nose": (list(range(27, 36)) + [39, 42], 0.006, 0.008),
    "mouth": (list(range(48, 60)), 0.006, 0.008),
    "eye_right": (list(range(17, 22)) + list(range(36, 42)), 0.005, 0.006),
    "eye_left": (list(range(22, 27)) + list(range(42, 48)), 0.005, 0.006),
}


def derive(mean: np.ndarray, triangles: np.ndarray, sets: dict[str, list[int]]) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Region weights and a one-line derivation note per region.

    mean: (N, 3) metres, model coordinates; triangles: (F, 3); sets: the package's vertex sets.
    """
    n = len(mean)
    adjacency = vertex_adjacency(triangles, n)

    def mask(idx) -> np.ndarray:
        m = np.zeros(n, bool)
        m[np.asarray(idx)] = True
        return m

    narrow, full = mask(sets["face_narrow"]), mask(sets["face"])
    outer = full & ~narrow
    rings = ring_distance(adjacency, outer, OVERLAP_RINGS)
    overlap = narrow & (rings <= OVERLAP_RINGS)
    weights = {
        "face_A": narrow,
        "back_head_B": mask(sets["head_neck"]),
        "intermediate_C": outer | overlap,
        "overlap_D": overlap,
    }
    notes = {
        "face_A": "ICT 'narrow face area' (vertices 0-6705): the region the RGB-D fit constrains",
        "back_head_B": "ICT 'head and neck' part (vertices 9409-11247): back of head and neck",
        "intermediate_C": "ICT full face area minus the narrow face (ears, temples, forehead top, "
                          "under the jaw), plus the overlap D",
        "overlap_D": f"narrow-face vertices within {OVERLAP_RINGS} edge rings of the rest of the full face area",
    }
    weights = {k: v.astype(np.float32) for k, v in weights.items()}

    # Swappable regions: frontal projection, restricted to the narrow face's front-facing side.
    lm = mean[sets["landmarks68"]]
    xy = mean[:, :2]
    for name, (idx, core, band) in SWAP_REGIONS.items():
        hull = convex_hull_2d(lm[idx, :2])
        w = smooth_falloff(polygon_distance(xy, hull), core, band)
        # only the front of the face: behind the landmarks' depth range there is cheek or ear
        z_min = lm[idx, 2].min() - 0.02
        w *= narrow & (mean[:, 2] > z_min)
        weights[name] = w
        notes[name] = (f"narrow-face vertices inside the frontal convex hull of Multi-PIE landmarks "
                       f"{idx[0]}-{idx[-1]} grown by {core * 1e3:.0f} mm (weight 1), smoothstep to 0 over "
                       f"a further {band * 1e3:.0f} mm, and less than 20 mm behind the rearmost of them")
    weights["eyes"] = np.maximum(weights["eye_left"], weights["eye_right"])
    notes["eyes"] = "union (max) of eye_left and eye_right"
    return weights, notes
