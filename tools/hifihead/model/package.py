"""The project's morphable-model package: one folder, plain arrays, a JSON manifest.

Layout (schema: ``data_schema/model-package.v1.schema.json``)::

    models/NAME/
      model.json        manifest: source, units, frame, counts, file names, derivations
      mean.ply          the mean (neutral) mesh, triangles, metres
      topology.npz      triangles (F,3), uv (T,2), triangle_uv (F,3), triangle_part (F,),
                        polygon_of_triangle (F,), part_names
      identity.npy      (K, N, 3) float32 identity basis, metres per unit coefficient
      expressions.npy   (E, N, 3) float32 expression offsets from the neutral mesh, metres
      vertex_sets.json  named vertex index lists (parts, landmarks, jawlines)
      regions.npz       per-vertex float32 weights in [0, 1] for named regions
      symmetry.npy      (N,) int32: index of each vertex's left/right mirror partner
      LICENSE           the source model's license

Model coordinates: metres, x towards the subject's left, y up, z out of the face
(right-handed). A shape is ``mean + sum_k c_k identity[k] + sum_e w_e expressions[e]`` with
identity coefficients c_k ~ N(0, 1) and expression weights w_e in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import artefacts
from ..errors import InputError

FORMAT = "hifihead.model-package/1"
VERTEX_SETS_FORMAT = "hifihead.vertex-sets/1"


@dataclass
class MorphableModel:
    """A loaded model package. Bases are memory-mapped: loading costs no time or memory."""

    mean: np.ndarray                  # (N, 3) float32, metres
    triangles: np.ndarray             # (F, 3) int32
    uv: np.ndarray                    # (T, 2) float32, UDIM: tile = floor(u)
    triangle_uv: np.ndarray           # (F, 3) int32 into uv
    triangle_part: np.ndarray         # (F,) int16 into part_names
    polygon_of_triangle: np.ndarray   # (F,) int32: the source polygon (quads give two triangles)
    part_names: list[str]
    identity: np.ndarray              # (K, N, 3) float32
    expressions: np.ndarray           # (E, N, 3) float32
    expression_names: list[str]
    vertex_sets: dict[str, list[int]]
    regions: dict[str, np.ndarray]    # name -> (N,) float32 weight in [0, 1]
    symmetry: np.ndarray              # (N,) int32
    manifest: dict[str, Any] = field(default_factory=dict)

    @property
    def n_vertices(self) -> int:
        return len(self.mean)

    def shape(self, identity: np.ndarray | None = None, expression: np.ndarray | None = None) -> np.ndarray:
        """Vertices (N, 3) float64 for identity coefficients (<= K,) and expression weights (<= E,).

        One float32 matrix-vector product per basis over the (memory-mapped) rows it needs: no
        float64 copy of a (K, N, 3) basis (10x faster; ~1e-9 m from a float64 product, far
        below the float32 the meshes are stored in)."""
        v = self.mean.astype(np.float64).copy()
        for c, basis in ((identity, self.identity), (expression, self.expressions)):
            if c is not None and len(c):
                k = len(c)
                v += (np.asarray(c, np.float32) @ np.asarray(basis[:k]).reshape(k, -1)).reshape(-1, 3)
        return v

    def face_triangles(self) -> np.ndarray:
        """Indices (F',) of the face-part triangles whose UVs lie in tile 0 (the face map)."""
        face = self.triangle_part == self.part_names.index("face")
        in_tile = np.floor(self.uv[self.triangle_uv, 0].mean(axis=1)) == 0
        return np.flatnonzero(face & in_tile)

    def mirror(self, vertices: np.ndarray) -> np.ndarray:
        """Left/right mirror image (N, 3) of a shape in model coordinates (x -> -x, relabelled)."""
        m = np.asarray(vertices)[self.symmetry].copy()
        m[:, 0] *= -1
        return m

    def landmarks(self, vertices: np.ndarray | None = None) -> np.ndarray:
        """The 68 Multi-PIE landmark positions (68, 3) of a shape (default: the mean)."""
        v = self.mean if vertices is None else vertices
        return np.asarray(v)[self.vertex_sets["landmarks68"]]


def save(model: MorphableModel, out: Path, extra_files: dict[str, bytes]) -> Path:
    """Write a package folder atomically; ``extra_files`` (e.g. LICENSE) are copied in."""
    with artefacts.atomic_dir(out) as tmp:
        artefacts.write_ply(tmp / "mean.ply", model.mean, model.triangles)
        np.savez_compressed(tmp / "topology.npz", triangles=model.triangles, uv=model.uv,
                            triangle_uv=model.triangle_uv, triangle_part=model.triangle_part,
                            polygon_of_triangle=model.polygon_of_triangle,
                            part_names=np.array(model.part_names))
        np.save(tmp / "identity.npy", np.ascontiguousarray(model.identity, np.float32))
        np.save(tmp / "expressions.npy", np.ascontiguousarray(model.expressions, np.float32))
        np.save(tmp / "symmetry.npy", model.symmetry.astype(np.int32))
        np.savez_compressed(tmp / "regions.npz", **{k: v.astype(np.float32) for k, v in model.regions.items()})
        artefacts.write_json(tmp / "vertex_sets.json", {"sets": model.vertex_sets}, VERTEX_SETS_FORMAT)
        for name, data in extra_files.items():
            (tmp / name).write_bytes(data)
        artefacts.write_json(tmp / "model.json", model.manifest, FORMAT)
    return out / "model.json"


def load(root: str | Path) -> MorphableModel:
    """Load a model package folder (bases memory-mapped read-only)."""
    root = Path(root)
    manifest = artefacts.read_json(root / "model.json", FORMAT)
    try:
        topo = np.load(root / "topology.npz")
        regions = dict(np.load(root / "regions.npz"))
        sets = artefacts.read_json(root / "vertex_sets.json", VERTEX_SETS_FORMAT)["sets"]
        model = MorphableModel(
            mean=artefacts.read_ply(root / "mean.ply")["vertices"],
            triangles=topo["triangles"], uv=topo["uv"], triangle_uv=topo["triangle_uv"],
            triangle_part=topo["triangle_part"], polygon_of_triangle=topo["polygon_of_triangle"],
            part_names=[str(p) for p in topo["part_names"]],
            identity=np.load(root / "identity.npy", mmap_mode="r"),
            expressions=np.load(root / "expressions.npy", mmap_mode="r"),
            expression_names=list(manifest["expressions"]["names"]),
            vertex_sets=sets, regions=regions,
            symmetry=np.load(root / "symmetry.npy"), manifest=manifest)
    except (OSError, KeyError, ValueError) as e:
        raise InputError(root, f"incomplete or corrupt model package ({e})") from None
    if model.identity.shape[1:] != model.mean.shape or model.expressions.shape[1:] != model.mean.shape:
        raise InputError(root, "basis shapes do not match the mean mesh")
    return model
