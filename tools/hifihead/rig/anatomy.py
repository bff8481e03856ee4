"""What the rig needs to know about the model topology, derived once from ICT's mean and
expression shapes (the same vertex indices hold for every head of that topology).

- skin: face, head_neck, mouth_socket and the eye sockets (one connected sheet);
- attached: lacrimal, eye_blend, eye_occlusion, eyelashes (they ride on the lids);
- jaw weight: teeth and gums_tongue vertices, 0 = fixed to the skull, 1 = moved rigidly by
  the jaw (from the share of the rigid jawOpen motion ICT gives each vertex; teeth rounded);
- tongue: the UV island of gums_tongue that moves with the jaw and holds the highest point
  of the midline behind the lower incisors (the tongue's back);
- lids: face vertices within LID_RINGS edge rings of each eye hole, split into upper and
  lower by the line through the eye corners (the visible lid: without the innermost
  HIDDEN_LID_RINGS, which ICT tucks behind the eyeball); lips: mouth-region face vertices split into
  upper and lower by how far jawOpen moves them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components

from ..model.package import MorphableModel
from ..model.topology import ring_distance, vertex_adjacency
from ..register.rigid import apply, umeyama
from ..synth.heads import per_model_cache

SKIN_PARTS = ("face", "head_neck", "mouth_socket", "eye_socket_left", "eye_socket_right")
ATTACHED_PARTS = ("lacrimal_left", "lacrimal_right", "eye_blend_left", "eye_blend_right",
                  "eye_occlusion_left", "eye_occlusion_right", "eyelashes_left", "eyelashes_right")
SIDES = ("left", "right")
LID_RINGS = 8          # edge rings around the eye hole that count as eyelid
HIDDEN_LID_RINGS = 3   # ICT's innermost rings (conjunctiva) cross its eyeball even at neutral
LIP_RINGS = 12         # edge rings around the mouth hole that count as lip


@dataclass
class Anatomy:
    """Vertex and triangle index sets of one topology (int64 arrays unless noted)."""

    skin: np.ndarray                  # (S,) vertices
    skin_triangles: np.ndarray        # (Fs, 3)
    attached: np.ndarray              # (A,) vertices that follow the lids
    eyeball: dict[str, np.ndarray]    # side -> vertices
    jaw_weight: np.ndarray            # (N,) float64 in [0, 1]
    jaw_vertices: np.ndarray          # vertices with jaw_weight > 0
    tongue: np.ndarray                # (T,) vertices
    lower_teeth: np.ndarray
    upper_teeth: np.ndarray
    upper_lid: dict[str, np.ndarray]
    lower_lid: dict[str, np.ndarray]
    visible_lid: dict[str, np.ndarray] # lid vertices outside the hidden rings
    lid_ring: np.ndarray              # (N,) edge rings from the nearest eye hole (LID_RINGS + 1 beyond)
    upper_lip: np.ndarray
    lower_lip: np.ndarray
    mouth_width_m: float


def part_triangles(model: MorphableModel, parts) -> np.ndarray:
    """Triangles (F', 3) of the named parts."""
    ids = [model.part_names.index(p) for p in parts]
    return np.asarray(model.triangles[np.isin(model.triangle_part, ids)], np.int64)


def part_vertices(model: MorphableModel, parts) -> np.ndarray:
    return np.concatenate([np.asarray(model.vertex_sets[p], np.int64) for p in parts])


def expression(model: MorphableModel, name: str) -> np.ndarray:
    return np.asarray(model.expressions[model.expression_names.index(name)], np.float64)


def components(triangles: np.ndarray, n: int) -> np.ndarray:
    """(n,) connected-component label of each vertex over the triangles' edges."""
    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]]])
    a = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    return connected_components(a, directed=False)[1]


def boundary_loops(triangles: np.ndarray, n: int) -> list[np.ndarray]:
    """Vertex sets of the boundary loops (edges used by one triangle) of a triangle set."""
    e = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    u, c = np.unique(e, axis=0, return_counts=True)
    b = u[c == 1]
    lab = components(np.c_[b, b[:, 1]], n)
    verts = np.unique(b)
    return [verts[lab[verts] == k] for k in np.unique(lab[verts])]


def jaw_motion(model: MorphableModel, name: str, lower_teeth: np.ndarray) -> np.ndarray:
    """The rigid motion (4, 4) that best maps the mean's lower teeth onto ICT's shape ``name``."""
    a = model.mean[lower_teeth].astype(np.float64)
    return umeyama(a, a + expression(model, name)[lower_teeth], scale=False)


def _jaw_weight(model: MorphableModel) -> tuple[np.ndarray, np.ndarray]:
    n = model.n_vertices
    teeth = np.asarray(model.vertex_sets["teeth"], np.int64)
    gums = np.asarray(model.vertex_sets["gums_tongue"], np.int64)
    d_open = expression(model, "jawOpen")
    lab = components(part_triangles(model, ["teeth"]), n)[teeth]
    moved = np.linalg.norm(d_open[teeth], axis=1) > 1e-3
    per_tooth = {k: moved[lab == k].mean() for k in np.unique(lab)}
    lower = teeth[np.array([per_tooth[k] > 0.5 for k in lab])]
    t = jaw_motion(model, "jawOpen", lower)
    idx = np.concatenate([teeth, gums])
    rigid = apply(t, model.mean[idx]) - model.mean[idx]
    share = (d_open[idx] * rigid).sum(1) / np.maximum((rigid ** 2).sum(1), 1e-12)
    w = np.zeros(n)
    w[idx] = np.clip(share, 0.0, 1.0)
    w[w < 0.02] = 0.0
    w[teeth] = 0.0
    w[lower] = 1.0                                  # teeth are rigid: all or nothing
    return w, lower


def _tongue(model: MorphableModel, w: np.ndarray, lower_teeth: np.ndarray) -> np.ndarray:
    tri = part_triangles(model, ["gums_tongue"])
    tuv = model.triangle_uv[np.isin(model.triangle_part, [model.part_names.index("gums_tongue")])]
    island = components(tuv, len(model.uv))[tuv[:, 0]]
    mean = model.mean.astype(np.float64)
    incisor_z = mean[lower_teeth, 2].max()
    best, best_y = None, -np.inf
    for k in np.unique(island):
        v = np.unique(tri[island == k])
        if w[v].min() < 0.9:                         # not carried whole by the jaw
            continue
        mid = v[(np.abs(mean[v, 0]) < 0.003) & (mean[v, 2] < incisor_z - 0.015)]
        if len(mid) and mean[mid, 1].max() > best_y:
            best, best_y = v, mean[mid, 1].max()
    if best is None:
        raise ValueError("no tongue island found in gums_tongue")
    return best


def _lids(model: MorphableModel, adj: sparse.csr_matrix, face_tri: np.ndarray) -> tuple[dict, dict, dict, np.ndarray]:
    mean = model.mean.astype(np.float64)
    loops = boundary_loops(face_tri, model.n_vertices)
    upper, lower, visible = {}, {}, {}
    rings = np.full(model.n_vertices, LID_RINGS + 1)
    for side in SIDES:
        centre = mean[np.asarray(model.vertex_sets[f"eyeball_{side}"])].mean(0)
        hole = min(loops, key=lambda lp: np.linalg.norm(mean[lp].mean(0) - centre))
        seed = np.zeros(model.n_vertices, bool)
        seed[hole] = True
        ring = ring_distance(adj, seed, LID_RINGS)
        rings = np.minimum(rings, ring)
        lid = np.flatnonzero(ring <= LID_RINGS)
        visible[side] = np.flatnonzero((ring >= HIDDEN_LID_RINGS) & (ring <= LID_RINGS))
        a, b = hole[np.argmin(mean[hole, 0])], hole[np.argmax(mean[hole, 0])]
        t = (mean[lid, 0] - mean[a, 0]) / (mean[b, 0] - mean[a, 0])
        above = mean[lid, 1] > mean[a, 1] + t * (mean[b, 1] - mean[a, 1])
        upper[side], lower[side] = lid[above], lid[~above]
    return upper, lower, visible, rings


def _lips(model: MorphableModel, adj: sparse.csr_matrix, face_tri: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    mean = model.mean.astype(np.float64)
    loops = boundary_loops(face_tri, model.n_vertices)
    mouth_centre = mean[model.vertex_sets["landmarks68"][48:68]].mean(0)
    hole = min(loops, key=lambda lp: np.linalg.norm(mean[lp].mean(0) - mouth_centre))
    seed = np.zeros(model.n_vertices, bool)
    seed[hole] = True
    lip = np.flatnonzero(ring_distance(adj, seed, LIP_RINGS) <= LIP_RINGS)
    d = np.linalg.norm(expression(model, "jawOpen")[lip], axis=1)
    low = d > 0.4 * d.max()
    width = float(np.ptp(mean[hole, 0]))
    return lip[~low], lip[low], width


def anatomy(model: MorphableModel) -> Anatomy:
    """The Anatomy of ``model``'s topology (cached per model)."""
    return per_model_cache(model, ("rig_anatomy",), lambda: _anatomy(model))


def _anatomy(model: MorphableModel) -> Anatomy:
    skin = part_vertices(model, SKIN_PARTS)
    face_tri = part_triangles(model, ["face"])
    adj = vertex_adjacency(face_tri, model.n_vertices)
    w, lower = _jaw_weight(model)
    upper_lid, lower_lid, visible_lid, lid_ring = _lids(model, adj, face_tri)
    upper_lip, lower_lip, width = _lips(model, adj, face_tri)
    return Anatomy(
        skin=np.sort(skin), skin_triangles=part_triangles(model, SKIN_PARTS),
        attached=part_vertices(model, ATTACHED_PARTS),
        eyeball={s: np.asarray(model.vertex_sets[f"eyeball_{s}"], np.int64) for s in SIDES},
        jaw_weight=w, jaw_vertices=np.flatnonzero(w > 0), tongue=_tongue(model, w, lower),
        lower_teeth=lower, upper_teeth=np.setdiff1d(np.asarray(model.vertex_sets["teeth"], np.int64), lower),
        upper_lid=upper_lid, lower_lid=lower_lid, visible_lid=visible_lid, lid_ring=lid_ring,
        upper_lip=upper_lip, lower_lip=lower_lip, mouth_width_m=width)
