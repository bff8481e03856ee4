"""What each pixel of a rendered image sees: the common output of the visibility passes
(``raycast`` with Open3D, ``zbuffer`` in numpy)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Fragments:
    """What each pixel of an (H, W) image sees.

    triangle: (H, W) int64 index into the triangles, -1 where no surface is hit.
    bary: (H, W, 3) float32 barycentric weights of the triangle's three corners (0 where no hit).
    depth: (H, W) float32 z in metres along the optical axis (0 where no hit).
    """

    triangle: np.ndarray
    bary: np.ndarray
    depth: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        return self.triangle >= 0

    def hits(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Compact form of the M pixels that hit something: flat pixel indices (M,),
        triangle ids (M,) and barycentrics (M, 3). Shading only these is much cheaper than
        working on whole images."""
        pix = np.flatnonzero(self.triangle >= 0)
        return pix, self.triangle.reshape(-1)[pix], self.bary.reshape(-1, 3)[pix]
