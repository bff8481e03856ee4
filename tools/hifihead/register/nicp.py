"""Optimal-step non-rigid ICP (Amberg, Romdhani, Vetter 2007) and landmark transfer with it.

Every template vertex v_i gets its own affine transform X_i (4, 3) so that [v_i, 1] X_i is the
deformed vertex. For a stiffness alpha the cost

    E(X) = || W (D X - U) ||^2 + alpha^2 || (M kron G) X ||^2 + beta^2 || D_L X - U_L ||^2

is quadratic in X (4n, 3): D (n, 4n) holds [v_i, 1] in row i; U (n, 3) are the closest
target points of the current deformation; W (n, n) the diagonal 0/1 weights that reject bad
correspondences (too far, normals too different, or on the target's open boundary); M (m, n)
the edge-vertex incidence of the template and G = diag(1, 1, 1, gamma) weighing the linear
part against the translation; D_L, U_L the landmark rows and their target positions. For each
alpha of a decreasing schedule the correspondences and X are updated alternately until X
settles (the "optimal step": each X is the exact minimiser for fixed correspondences), solved
as sparse normal equations with SuperLU. The problem is normalised first (template centred,
scaled to unit bounding-box diagonal) so that the default schedule does not depend on units.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import splu

from . import rigid
from ..geometry import triangle_normals, vertex_normals
from .surface import Surface, submesh

# (alpha, beta) pairs: stiff to flexible, landmarks fading out (after menpo3d's defaults)
DEFAULT_SCHEDULE = ((50.0, 5.0), (20.0, 2.0), (5.0, 0.5), (2.0, 0.0), (0.8, 0.0), (0.5, 0.0), (0.35, 0.0), (0.2, 0.0))


@dataclass
class NicpResult:
    vertices: np.ndarray          # (n, 3) registered template vertices, target frame
    initial: np.ndarray           # (4, 4) the similarity applied to the template before NICP
    inliers: np.ndarray           # (n,) bool: correspondence accepted in the last iteration
    residuals: dict = field(default_factory=dict)   # see residuals()
    iterations: list[int] = field(default_factory=list)  # inner iterations per stiffness
    factorisations: int = 0       # sparse LU factorisations (the expensive part)


def edges_of(triangles: np.ndarray) -> np.ndarray:
    """Unique undirected edges (m, 2) of a triangle mesh."""
    t = np.asarray(triangles, np.int64)
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    n = int(t.max()) + 1
    key = np.unique(e[:, 0] * n + e[:, 1])
    return np.column_stack([key // n, key % n])


def nicp(template: np.ndarray, template_triangles: np.ndarray, target: np.ndarray, target_triangles: np.ndarray,
         template_landmarks: np.ndarray | None = None, target_landmarks: np.ndarray | None = None,
         initial: np.ndarray | None = None, schedule=DEFAULT_SCHEDULE, gamma: float = 1.0,
         max_distance: float = 0.01, max_normal_angle_deg: float = 60.0,
         max_inner: int = 50, eps: float = 1e-5,
         refactor_fraction: float = 0.01) -> NicpResult:
    """Register a template mesh onto a target mesh of another topology.

    template (n, 3), template_triangles (f, 3); target (N, 3), target_triangles (F, 3), same
    units (metres). template_landmarks (L,) vertex indices with target_landmarks (L, 3)
    positions: used for the initial similarity (Umeyama) unless ``initial`` (4, 4) is given,
    and as the landmark term while beta > 0. max_distance: correspondences farther than this
    (target units) are rejected; max_normal_angle_deg likewise for normal disagreement. Each
    stiffness step iterates until the template moves less than eps (RMS, in units of the
    template's bounding-box diagonal) or max_inner times; the sparse factorisation is redone
    when more than refactor_fraction of the rejection decisions changed since the last one.
    """
    tv = np.asarray(template, np.float64)
    tt = np.asarray(template_triangles, np.int64)
    n = len(tv)
    have_lm = template_landmarks is not None and target_landmarks is not None
    if initial is None:
        initial = (rigid.umeyama(tv[template_landmarks], target_landmarks, scale=True) if have_lm else np.eye(4))
    v0 = rigid.apply(initial, tv)

    # normalise: template centred, unit bounding-box diagonal
    centre = v0.mean(axis=0)
    unit = float(np.linalg.norm(v0.max(axis=0) - v0.min(axis=0)))
    v = (v0 - centre) / unit
    surface = Surface((np.asarray(target, np.float64) - centre) / unit, target_triangles)
    lm_idx = np.asarray(template_landmarks, np.int64) if have_lm else np.zeros(0, np.int64)
    lm_pos = (np.asarray(target_landmarks, np.float64) - centre) / unit if have_lm else np.zeros((0, 3))

    edges = edges_of(tt)
    m = len(edges)
    rows = np.repeat(np.arange(m), 2)
    inc = sparse.csr_matrix((np.tile([1.0, -1.0], m), (rows, edges.ravel())), shape=(m, n))
    stiff = sparse.kron(inc, sparse.diags([1.0, 1.0, 1.0, gamma])).tocsr()        # (4m, 4n)
    stiff_gram = (stiff.T @ stiff).tocsc()
    vh = np.hstack([v, np.ones((n, 1))])                                            # (n, 4)
    d = sparse.csr_matrix((vh.ravel(), (np.repeat(np.arange(n), 4), np.arange(4 * n))), shape=(n, 4 * n))
    d_lm = d[lm_idx]
    x = np.tile(np.vstack([np.eye(3), np.zeros((1, 3))]), (n, 1))                  # (4n, 3) identity
    cos_max = np.cos(np.radians(max_normal_angle_deg))
    limit = max_distance / unit
    inliers = np.ones(n, bool)
    iterations = []

    n_factor = 0
    for alpha, beta in schedule:
        base = alpha ** 2 * stiff_gram
        b_lm = np.zeros((4 * n, 3))
        if beta > 0 and len(lm_idx):
            base = base + beta ** 2 * (d_lm.T @ d_lm)
            b_lm = beta ** 2 * (d_lm.T @ lm_pos)
        lu, lu_inliers = None, None
        cur = d @ x
        for inner in range(1, max_inner + 1):
            c = surface.closest(cur)
            nrm = vertex_normals(cur, tt)
            inliers = (c.distance <= limit) & ~c.on_boundary & (np.abs((nrm * c.normal).sum(axis=1)) >= cos_max)
            # The matrix depends on the correspondences only through the rejection weights, and
            # the inner loop is ICP-slow (tens of iterations), so the LU factorisation is kept
            # while few weights change: a vertex rejected since is asked to stay where it is, one
            # accepted since waits for the next factorisation.
            if lu is None or (inliers != lu_inliers).sum() > refactor_fraction * n:
                w = sparse.diags(inliers.astype(np.float64))
                lu = splu((base + d.T @ w @ d).tocsc(), permc_spec="COLAMD")
                lu_inliers = inliers
                n_factor += 1
            goal = np.where(inliers[:, None], c.points, cur)
            x = lu.solve(np.asarray(d.T @ (lu_inliers[:, None] * goal) + b_lm))
            new = d @ x
            step = float(np.sqrt(((new - cur) ** 2).sum(axis=1).mean()))
            cur = new
            if step < eps:
                break
        iterations.append(inner)

    registered = (d @ x) * unit + centre
    res = NicpResult(registered, initial, inliers, iterations=iterations, factorisations=n_factor)
    res.residuals = residuals(registered, tt, np.asarray(target, np.float64), np.asarray(target_triangles, np.int64))
    return res


def covered(registered: np.ndarray, triangles: np.ndarray, target: np.ndarray, target_triangles: np.ndarray,
            max_normal_angle_deg: float = 60.0) -> tuple[np.ndarray, np.ndarray]:
    """Which target vertices (N,) the registered template covers, and their distances (N,) to it.

    Covered: the closest registered point is not on the registered mesh's open boundary and
    the target vertex normal agrees with the registered surface's there (within
    max_normal_angle_deg; the relative orientation of the two windings is taken from the
    closest tenth of the vertices).
    """
    back = Surface(registered, triangles).closest(target)
    dots = (vertex_normals(target, target_triangles) * back.normal).sum(axis=1)
    close = back.distance <= np.percentile(back.distance, 10)
    orientation = 1.0 if np.median(dots[close]) >= 0 else -1.0
    ok = ~back.on_boundary & (orientation * dots >= np.cos(np.radians(max_normal_angle_deg)))
    return ok, back.distance


def residuals(registered: np.ndarray, triangles: np.ndarray, target: np.ndarray, target_triangles: np.ndarray,
              max_distance: float = 0.01) -> dict:
    """Distances (mm stats) registered -> target surface, and target -> registered surface.

    registered (n, 3) / triangles (f, 3); target (N, 3) / target_triangles (F, 3). The second
    direction counts only the target vertices the template covers (see covered()) within
    max_distance: the back of a head, the neck under the chin or the inside of a mouth bag
    have closest points inside a face mask too, so without a cap they would count. How many
    covered vertices the cap drops is reported (``n_far``).
    """
    fwd = Surface(target, target_triangles).closest(registered).distance * 1e3
    ok, dist = covered(registered, triangles, target, target_triangles)
    near = ok & (dist <= max_distance)
    return {"registered_to_target": _stats(fwd),
            "target_to_registered": {**_stats(dist[near] * 1e3), "n_far": int((ok & ~near).sum())}}


def _stats(v: np.ndarray) -> dict:
    return {"n": int(len(v)), "median": float(np.median(v)), "mean": float(v.mean()),
            "p90": float(np.percentile(v, 90)), "max": float(v.max())} if len(v) else {"n": 0}


# --- landmarks on a head of another topology ---------------------------------------------------

@dataclass
class LandmarkTransfer:
    landmarks: np.ndarray        # (68, 3) on the external head's surface, its frame, metres
    registered: np.ndarray       # (n, 3) the registered template (template region vertices)
    template_vertices: np.ndarray  # (n,) model vertex indices of the template region
    triangles: np.ndarray        # (f, 3) into registered
    alignment: np.ndarray        # (4, 4) model -> head: coarse placement refined by similarity ICP
    scale_to_m: float            # head units -> metres factor used
    face_vertices: np.ndarray    # (K,) head vertex indices the registered template covers within 2 mm
    residuals: dict              # NICP residuals (mm) and the landmark snap distances (mm)


def load_obj_mesh(obj_path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (N, 3) as stored and triangles (F, 3) of an OBJ (quads split)."""
    from ..errors import InputError
    from ..model.obj import read_obj, triangulate
    path = Path(obj_path)
    try:
        mesh = read_obj(path.read_bytes())
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except ValueError as e:
        raise InputError(path, f"not a usable OBJ mesh ({e})") from None
    if len(mesh.faces) == 0:
        raise InputError(path, "OBJ has no faces")
    tris, _ = triangulate(mesh.faces)
    return mesh.vertices, tris


def landmarks_on_external_head(obj_path: str | Path, model, scale_to_m: float | None = None,
                               region: str = "face_narrow", schedule=DEFAULT_SCHEDULE) -> LandmarkTransfer:
    """The 68 Multi-PIE landmarks (68, 3) on a head mesh of another topology, in metres.

    The head must be roughly canonical like the model (y up, z out of the face; FFHQ-UV /
    HIFI3D heads are, in decimetres). Steps: scale to metres (``scale_to_m``, else guessed from
    the size), translate the model's mean so that its nose tip (landmark 30) sits on the head's
    most forward vertex, robust similarity ICP of the model's ``region`` onto the head, NICP,
    then each landmark vertex of the registered template is snapped to the head's surface.
    Returned positions are in the head's own frame, scaled to metres. Also returns the head
    vertices the registered face region covers (a face region for scoring that leaves out the
    mouth bag and eye sockets).
    """
    from ..model.obj import UNITS, detect_units
    raw_v, tris = load_obj_mesh(obj_path)
    s = UNITS[detect_units(raw_v, obj_path)] if scale_to_m is None else float(scale_to_m)
    head = raw_v * s
    region_idx = np.asarray(model.vertex_sets[region], np.int64)
    region_idx, region_tris = submesh(model.triangles, region_idx, model.n_vertices)
    tv = model.mean.astype(np.float64)[region_idx]
    lm_model = np.asarray(model.vertex_sets["landmarks68"], np.int64)
    remap = np.full(model.n_vertices, -1, np.int64)
    remap[region_idx] = np.arange(len(region_idx))
    lm_local = remap[lm_model]
    if (lm_local < 0).any():
        raise ValueError(f"region {region!r} does not contain all 68 landmark vertices")

    # coarse: nose tip onto the most forward head vertex (no rotation: both canonical)
    coarse = np.eye(4)
    coarse[:3, 3] = head[np.argmax(head[:, 2])] - model.mean[lm_model[30]]
    surface = Surface(head, tris)
    normals = vertex_normals(model.mean, model.triangles)[region_idx]
    icp = rigid.icp(tv, normals, surface, init=coarse, scale=True, max_distance=0.02, point_to_point_iterations=10)
    res = nicp(tv, region_tris, head, tris, initial=icp.transform, schedule=schedule)
    snap = surface.closest(res.vertices[lm_local])
    residuals = dict(res.residuals)
    residuals["landmark_snap_mm"] = _stats(snap.distance * 1e3)
    residuals["icp"] = {"iterations": icp.iterations, "converged": icp.converged, "scale": rigid.scale_of(icp.transform),
                        "inlier_fraction": icp.inlier_fraction}
    residuals["nicp_inlier_fraction"] = float(res.inliers.mean())
    # the head is nearly mirror-symmetric about x = 0: mirrored landmark pairs should agree
    pairs = model_mirror_pairs(model)
    lm = snap.points
    mirrored = lm[pairs[:, 1]] * np.array([-1.0, 1.0, 1.0])
    residuals["landmark_mirror_asymmetry_mm"] = _stats(np.linalg.norm(lm[pairs[:, 0]] - mirrored, axis=1) * 1e3)
    # folds: registered triangles whose normal turned against the template's
    n0, _ = triangle_normals(rigid.apply(icp.transform, tv), region_tris)
    n1, _ = triangle_normals(res.vertices, region_tris)
    residuals["flipped_triangles"] = int(((n0 * n1).sum(axis=1) < 0).sum())
    ok, dist = covered(res.vertices, region_tris, head, tris)
    face = np.flatnonzero(ok & (dist <= 0.002))
    return LandmarkTransfer(lm, res.vertices, region_idx, region_tris, icp.transform, s, face, residuals)


def model_mirror_pairs(model) -> np.ndarray:
    """(68, 2) Multi-PIE landmark index pairs (i, mirror of i) from the model's symmetry map."""
    lm = np.asarray(model.vertex_sets["landmarks68"], np.int64)
    where = {int(v): i for i, v in enumerate(lm)}
    return np.array([(i, where[int(model.symmetry[v])]) for i, v in enumerate(lm)], np.int64)
