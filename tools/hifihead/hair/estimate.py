"""Hair attributes from the selected views: a hair mask per view, then hairline height, length,
volume, tie (ponytail / bun) and a de-lit colour.

Per view the fitted head (optimize's pose, the rig's neutral head) is ray-cast into the
image, which gives every head pixel its model-space point, its part and its camera normal.
The hair masks combine these cues, over all views together:
- the person: MediaPipe's selfie segmentation (the model in the mediapipe wheel) and the
  depth (closer than the wall behind, or at the head's distance for loose strands);
- the skin: a colour model (CIELAB median and spread, de-lit by optimize's SH) of the cheeks
  and nose; hair is person that is surely not skin-coloured;
- where hair can be: the head render above the brows (the scalp), and the halo: person
  pixels around the render at the head's depth, above the chin, which is where a short cap
  or the volume lies in front views (the fit tends to take a thin cap into the head);
- seeds: non-skin pixels of the scalp and the halo. Their share of the upper head (> 6 cm
  above the brows, all views) is the bald test: a real bald scalp the fit leaves outside the
  render is skin-coloured, so it gives no seeds;
- the hair's own colour, learnt from the seeds of all views at once (so a view whose hair is
  barely distinct from skin borrows the colour the side views saw), which extends each
  view's mask to hair-coloured pixels (nearer the hair model than the skin model) of the
  scalp, the halo, beside the face and hanging below the chin, connected to its seeds.
Heights are metres above the brow line of the head (the mean of the 10 brow landmarks).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .. import artefacts
from ..capture.camera import Intrinsics
from ..color import srgb_decode_8bit
from ..errors import InputError
from ..geometry import vertex_normals
from ..render.raycast import camera_rays, interpolate, raycast
from ..score.texture import linear_rgb_to_lab

SKIN_PARTS = ("face", "head_neck")
SCALP_FROM_M = 0.015         # scalp zone: this far above the brow line
UPPER_HEAD_M = 0.06          # coverage is measured above this height
SKIN_REF_M = (-0.06, -0.015)  # the skin colour model's face band (cheeks, nose), below the brow line
SKIN_DISTANCE = 4.0          # skin-model distance (in robust spreads) beyond which a pixel is surely not skin
HAIR_DISTANCE = 3.0          # hair-model distance within which a pixel has the hair's colour
HALO_WIDTH = 0.5             # the halo reaches this share of the head's image width beyond its render
HALO_DEPTH_M = 0.06          # halo pixels lie at most this far behind the head's farthest rendered point
HANGING_BELOW_CHIN_M = 0.08  # hair hanging beside the face is followed this far below the chin
EAR_MARGIN_M = 0.05          # hair reaching this far below the ear lobe is longer than "above ears"
BALD_COVERAGE = 0.17         # below this seed share of the upper head (all views), the head is bald


@dataclass
class Head:
    """The fitted head: vertices (N, 3) m (model coordinates), render triangles (F, 3) with
    their part names (F,), and the landmark heights."""

    vertices: np.ndarray
    triangles: np.ndarray
    part: np.ndarray
    landmarks68: np.ndarray

    @property
    def brow_y(self) -> float:
        return float(self.landmarks68[17:27, 1].mean())

    @property
    def skin_triangles(self) -> np.ndarray:
        return self.triangles[np.isin(self.part, SKIN_PARTS)]


@dataclass
class View:
    """One selected view: colour (H, W, 3) uint8 sRGB, depth (H, W) m (0 = none), intrinsics,
    model_to_camera (4, 4) and SH lighting (9, 3) from optimize."""

    group: str
    color: np.ndarray
    depth: np.ndarray
    K: Intrinsics
    model_to_camera: np.ndarray
    sh: np.ndarray


@dataclass
class ViewHair:
    """Per-view analysis: masks (H, W) bool and model points (H, W, 3) of hair pixels (NaN
    where unknown), with what the colour needs (linear colour and irradiance of on-head hair)."""

    group: str
    hair: np.ndarray
    head: np.ndarray
    scalp: np.ndarray
    person: np.ndarray
    upper: np.ndarray               # where the bald test looks
    seed: np.ndarray                # surely hair
    points: np.ndarray              # (H, W, 3) model points of hair pixels
    head_points: np.ndarray         # (H, W, 3) model points of head pixels
    on_head_linear: np.ndarray      # (M, 3) linear colour of hair pixels on the head render
    on_head_irradiance: np.ndarray  # (M, 3) optimize's SH irradiance at their normals
    all_linear: np.ndarray          # (K, 3) every hair pixel
    ambient: np.ndarray             # (3,) the SH's constant term
    notes: list[str] = field(default_factory=list)


def load_views(views_dir: Path, optimize_doc: dict) -> list[View]:
    """The views optimize used (poses and SH), read from the select-frames folder."""
    doc = artefacts.read_json(views_dir / "views.json", "hifihead.views/1")
    by_group = {v["group"]: v for v in doc["views"]}
    out = []
    for used in optimize_doc.get("views_used", []):
        v = by_group.get(used["group"])
        if v is None:
            continue
        color = artefacts.read_image(views_dir / v["color"])[..., :3]
        d = artefacts.read_exr(views_dir / v["depth"])
        d = np.asarray(d[..., 0] if d.ndim == 3 else d, np.float32)
        K = Intrinsics.from_json(v["color_intrinsics"])
        if color.shape[:2] != (K.height, K.width):
            raise InputError(views_dir / v["color"], f"image is {color.shape[1]}x{color.shape[0]}, intrinsics say {K.width}x{K.height}")
        if d.shape != color.shape[:2]:
            d = cv2.resize(d, (K.width, K.height), interpolation=cv2.INTER_NEAREST)
        sh = np.asarray(used["sh"], np.float64).reshape(3, 9).T
        out.append(View(used["group"], color, np.where(np.isfinite(d), d, 0), K,
                        np.asarray(used["model_to_camera"], np.float64).reshape(4, 4), sh))
    if not out:
        raise InputError(views_dir / "views.json", "none of optimize's views is in this folder")
    return out


class PersonSegmenter:
    """MediaPipe selfie segmentation (person vs background), the model shipped in the wheel."""

    def __init__(self):
        from ..mp import mp
        self._seg = mp.solutions.selfie_segmentation.SelfieSegmentation(model_selection=0)

    def __call__(self, color: np.ndarray) -> np.ndarray:
        res = self._seg.process(np.ascontiguousarray(color))
        if res.segmentation_mask is None:
            return np.zeros(color.shape[:2], np.float32)
        return np.asarray(res.segmentation_mask, np.float32)

    def close(self) -> None:
        self._seg.close()


def irradiance(normals_cam: np.ndarray, sh: np.ndarray) -> np.ndarray:
    """Optimize's SH irradiance (M, 3) at camera-frame unit normals (M, 3); sh (9, 3)."""
    from ..render.sh import sh_basis      # numpy: this stage needs no torch
    return sh_basis(np.asarray(normals_cam, np.float64)) @ sh


def _robust(lab: np.ndarray, floor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    med = np.median(lab, axis=0)
    spread = np.maximum(1.4826 * np.median(np.abs(lab - med), axis=0), floor)
    return med, spread


def _distance(lab: np.ndarray, med: np.ndarray, spread: np.ndarray) -> np.ndarray:
    return np.sqrt((((lab - med) / spread) ** 2).sum(-1))


@dataclass
class HeadPixels:
    """The fitted head ray-cast into one view: mask and rendered depth (H, W); per pixel
    (H*W rows) the model point (NaN off the head), the camera-frame unit normal and the part."""

    mask: np.ndarray
    depth: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    part: np.ndarray


def render_head(view: View, head: Head) -> HeadPixels:
    """Ray-cast the head in the view's pose (optimize's model_to_camera)."""
    K = view.K
    R, t = view.model_to_camera[:3, :3], view.model_to_camera[:3, 3]
    v_cam = head.vertices @ R.T + t
    frags = raycast(v_cam, head.triangles, K, camera_rays(K))
    pix, tri, bary = frags.hits()
    n = K.height * K.width
    pts = np.full((n, 3), np.nan)
    pts[pix] = interpolate(tri, bary, head.vertices[head.triangles])
    n_cam = np.zeros((n, 3))
    vn = vertex_normals(v_cam, head.triangles)
    n_cam[pix] = interpolate(tri, bary, vn[head.triangles])
    n_cam[pix] /= np.maximum(np.linalg.norm(n_cam[pix], axis=1, keepdims=True), 1e-9)
    part = np.full(n, "", dtype=object)
    part[pix] = head.part[tri]
    return HeadPixels(frags.mask, np.where(frags.mask, frags.depth, 0.0), pts, n_cam, part)


@dataclass
class _Cues:
    """One view's per-pixel cues (rows of the flattened H x W image)."""

    view: View
    px: HeadPixels
    linear: np.ndarray          # (N, 3) linear colour
    irr: np.ndarray             # (N, 3) the SH irradiance it is de-lit by
    lab: np.ndarray             # (N, 3) CIELAB of the de-lit colour
    points: np.ndarray          # (N, 3) model point: the head's, else back-projected at the sensor depth
    y_rel: np.ndarray           # (N,) model height above the brow line
    person: np.ndarray          # (N,) bool
    d_skin: np.ndarray          # (N,) distance to the skin colour model (inf: no model)
    scalp: np.ndarray           # (N,) bool: head render above the brows, inside the rim
    halo: np.ndarray            # (N,) bool: person around the head render, not behind it
    beside: np.ndarray          # (N,) bool: head render beside the face, below the brows
    hanging: np.ndarray         # (N,) bool: person near the head down to below the chin (long hair)
    seed: np.ndarray            # (N,) bool: surely hair (not skin, above the brows)
    upper: np.ndarray           # (N,) bool: where the bald test looks (scalp or halo, > 6 cm above the brows)
    notes: list[str]


def _cues(view: View, head: Head, person_prob: np.ndarray, px: HeadPixels) -> _Cues:
    K = view.K
    H, W = K.height, K.width
    R, t = view.model_to_camera[:3, :3], view.model_to_camera[:3, 3]
    on = px.mask.reshape(-1)
    pix = np.flatnonzero(on)
    pts, part = px.points, px.part
    skinlike_part = np.isin(part, SKIN_PARTS)

    linear = srgb_decode_8bit(view.color.reshape(-1, 3))
    # colours compared de-lit: on the head by the SH irradiance at its normals (so a shadowed
    # cheek stays skin), elsewhere by the light's constant term
    irr = np.broadcast_to(np.maximum(view.sh[0], 0.05), (H * W, 3)).copy()
    irr[pix] = np.maximum(irradiance(px.normals[pix], view.sh), 0.05)
    lab = linear_rgb_to_lab(linear / irr)
    has_head = bool(px.mask.any())
    head_far = float(px.depth[px.mask].max()) if has_head else 1.0
    head_near = float(px.depth[px.mask].min()) if has_head else 0.2
    d = view.depth.reshape(-1)
    seg = person_prob.reshape(-1) > 0.5
    # depth: the person is nearer than 25 cm behind the head's farthest rendered point; the
    # segmentation misses loose strands, the depth sees them at the head's distance
    near = (d <= 0) | (d < head_far + 0.25)
    at_head = (d > head_near - 0.1) & (d < head_far + 0.1)
    person = seg & near | on | at_head

    # model points of every pixel: the head's, else the sensor depth near the head (the head's depth elsewhere)
    z = np.where((d > 0) & (d < head_far + 0.25), d, float(np.median(px.depth[px.mask])) if has_head else 0.5)
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    p_cam = np.stack([(uu.reshape(-1) - K.cx) / K.fx * z, (vv.reshape(-1) - K.cy) / K.fy * z, z], -1)
    points = np.where(on[:, None], pts, (p_cam - t) @ R)
    y_rel = points[:, 1] - head.brow_y
    chin = float(head.landmarks68[8, 1]) - head.brow_y

    notes: list[str] = []
    ref = on & (part == "face") & (y_rel > SKIN_REF_M[0]) & (y_rel < SKIN_REF_M[1]) & (np.abs(pts[:, 0]) < 0.05)
    if ref.sum() >= 50:
        # lightness varies with the shading, chroma tells skin from hair: a wide floor on L
        d_skin = _distance(lab, *_robust(lab[ref], np.array([10.0, 2.0, 2.0])))
    else:
        notes.append(f"{view.group}: too little face skin visible for a skin colour model")
        d_skin = np.zeros(H * W)
    # the scalp, less what may show the wall: the render's rim (a small misfit; phone depth
    # is too smooth at the silhouette to tell) and pixels far behind the head
    width = float(np.ptp(np.flatnonzero(px.mask.any(axis=0)))) if has_head else 0.0
    k = max(3, int(0.04 * width)) | 1
    inner = cv2.erode(px.mask.astype(np.uint8), np.ones((k, k), np.uint8)).reshape(-1) > 0
    behind = (d > 0) & (d > px.depth.reshape(-1) + 0.03)
    scalp = on & inner & skinlike_part & (y_rel > SCALP_FROM_M) & ~behind
    # around the render: hair beyond the fitted head (volume, a cap the fit did not take in);
    # a real bald scalp the fit missed is there too, and the skin test keeps it out
    out_dist = cv2.distanceTransform((~px.mask).astype(np.uint8), cv2.DIST_L2, 5).reshape(-1)
    around = ~on & (out_dist < HALO_WIDTH * width)
    halo = around & (y_rel > chin) & person & (((d > 0) & (d < head_far + HALO_DEPTH_M)) | seg & (d <= 0))
    beside = on & skinlike_part & (np.abs(pts[:, 0]) > 0.05) & (y_rel < SCALP_FROM_M)
    # loose strands over the background: the segmentation's edge is a few pixels short
    near_person = cv2.dilate(person.reshape(H, W).astype(np.uint8), np.ones((9, 9), np.uint8)).reshape(-1) > 0
    hanging = around & near_person & near & (y_rel > chin - HANGING_BELOW_CHIN_M)
    seed = ((scalp & seg) | halo) & (d_skin > SKIN_DISTANCE)
    upper = (scalp | halo) & (y_rel > UPPER_HEAD_M)
    return _Cues(view, px, linear, irr, lab, points, y_rel, person, d_skin, scalp, halo, beside, hanging, seed, upper, notes)


def seed_coverage(upper: list[np.ndarray], seed: list[np.ndarray]) -> float:
    """Share of the upper head (scalp render and halo > 6 cm above the brows, every view) that
    is surely hair: the bald test."""
    n = sum(int(u.sum()) for u in upper)
    return sum(int((u & s).sum()) for u, s in zip(upper, seed)) / max(n, 1)


def analyse_views(views: list[View], head: Head, person_probs: list[np.ndarray],
                  pixels: list[HeadPixels] | None = None) -> list[ViewHair]:
    """The hair masks of all views together: seeds (non-skin pixels of the scalp and around
    the head, above the brows) in every view; unless the head is bald by their coverage, a hair
    colour model learnt from the seeds of all views extends every view's mask to
    hair-coloured pixels of the scalp, around the head and beside the face, connected to that
    view's seeds."""
    pixels = pixels if pixels is not None else [render_head(v, head) for v in views]
    cues = [_cues(v, head, p, px) for v, p, px in zip(views, person_probs, pixels)]
    hairs = [c.seed.copy() for c in cues]
    pool = np.concatenate([c.lab[c.seed] for c in cues])
    bald = seed_coverage([c.upper for c in cues], [c.seed for c in cues]) < BALD_COVERAGE
    if not bald and len(pool) >= 30:
        hair_model = _robust(pool, np.array([6.0, 3.0, 3.0]))
        for i, c in enumerate(cues):
            H, W = c.view.K.height, c.view.K.width
            d_hair = _distance(c.lab, *hair_model)
            hairlike = (d_hair < HAIR_DISTANCE) & (d_hair < c.d_skin)
            core = (c.seed & (d_hair < 2 * HAIR_DISTANCE)) | (hairlike & c.halo)
            cand = core | (hairlike & (c.scalp | c.halo | c.beside | c.hanging))
            # keep what connects to the seeds (gaps between strands closed for the connection only)
            closed = cv2.morphologyEx(cand.reshape(H, W).astype(np.uint8), cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
            n, labels = cv2.connectedComponents(closed, connectivity=8)
            keep = np.zeros(n, bool)
            keep[np.unique(labels.reshape(-1)[core])] = True
            keep[0] = False
            hairs[i] = cand & keep[labels.reshape(-1)]
    return [_view_hair(c, h) for c, h in zip(cues, hairs)]


def _view_hair(c: _Cues, hair: np.ndarray) -> ViewHair:
    H, W = c.view.K.height, c.view.K.width
    on = c.px.mask.reshape(-1)
    points = c.points.copy()
    points[~hair] = np.nan
    facing = np.abs(c.px.normals[:, 2]) > 0.3           # where optimize's SH light is trustworthy
    oh = hair & on & c.scalp & facing
    return ViewHair(group=c.view.group, hair=hair.reshape(H, W), head=c.px.mask, scalp=c.scalp.reshape(H, W),
                    person=c.person.reshape(H, W), points=points.reshape(H, W, 3),
                    head_points=c.px.points.reshape(H, W, 3), upper=c.upper.reshape(H, W), seed=c.seed.reshape(H, W),
                    on_head_linear=c.linear[oh], on_head_irradiance=c.irr[oh],
                    all_linear=c.linear[hair], ambient=c.view.sh[0].copy(), notes=c.notes)


@dataclass
class Attributes:
    """What the views say about the hair (heights in m above the brow line, lengths below)."""

    coverage: float                 # hair share of the visible upper scalp
    hairline_m: float | None        # front hairline height on the face's midline (None: no hair there)
    fringe: bool                    # hair reaches down to the brows on the forehead
    volume_m: float                 # hair's reach beyond the head silhouette, above the brows
    length_m: float                 # how far below the brows the hair beside the face reaches
    length_class: str
    tie: str | None                 # "ponytail" | "bun" | None
    colour_linear: list[float] | None
    hair_pixels: int
    notes: list[str]

    def to_json(self) -> dict:
        from dataclasses import asdict
        return asdict(self)


def _hairline(front: ViewHair, head: Head) -> tuple[float | None, bool]:
    """Front hairline on the midline strip: the top of the highest mostly-bare 5 mm height
    bin below 9.5 cm (None without hair there); a fringe when that is under 3 cm."""
    P = front.head_points
    y = P[..., 1] - head.brow_y
    mid = front.head & (np.abs(P[..., 0]) < 0.025) & (y > 0.0) & (y < 0.11)
    if mid.sum() < 30:
        return None, False
    bins = np.arange(0.0, 0.11, 0.005)
    idx = np.digitize(y[mid], bins) - 1
    count = np.bincount(idx, minlength=len(bins))
    hair_frac = np.bincount(idx, weights=front.hair[mid].astype(float), minlength=len(bins)) / np.maximum(count, 1)
    bare = (count > 0) & (hair_frac < 0.5)
    if not ((count > 0) & ~bare).any():
        return None, False
    upper = np.flatnonzero(bare & (bins < 0.095))
    hairline = float(bins[upper.max()] + 0.005) if len(upper) else 0.0
    return hairline, hairline < 0.03


def summarise(views: list[View], analyses: list[ViewHair], head: Head) -> Attributes:
    """Attributes from the per-view masks (front view for hairline, volume and length)."""
    notes = [n for a in analyses for n in a.notes]
    front_i = next((i for i, a in enumerate(analyses) if a.group == "front"), 0)
    front, fview = analyses[front_i], views[front_i]
    lm = head.landmarks68
    coverage = seed_coverage([a.upper for a in analyses], [a.seed for a in analyses])
    hair_pixels = int(sum(a.hair.sum() for a in analyses))
    if sum(int(a.upper.sum()) for a in analyses) < 50:
        notes.append("the upper scalp is not visible in any view")
    hairline, fringe = _hairline(front, head)

    # volume: hair pixels outside the head silhouette above the brow line, in mm of the head's depth
    dist = cv2.distanceTransform((~front.head).astype(np.uint8), cv2.DIST_L2, 5)
    brow_row = _brow_row(fview, head)
    rows = np.arange(front.hair.shape[0])[:, None]
    outside = front.hair & ~front.head & (rows < brow_row)
    z_head = float(np.median(fview.depth[front.head & (fview.depth > 0)])) if (front.head & (fview.depth > 0)).any() else \
        float(fview.model_to_camera[2, 3])
    volume = float(np.percentile(dist[outside], 90)) * z_head / fview.K.fx if outside.sum() > 20 else 0.0

    # length: the lowest hair beside the face (front view), in model heights
    P = front.points
    y = P[..., 1] - head.brow_y
    beside = front.hair & ~np.isnan(y) & (np.abs(P[..., 0]) > 0.04)
    length = float(max(-np.percentile(y[beside], 2), 0.0)) if beside.sum() > 20 else 0.0
    ear = head.brow_y - float(lm[2, 1]) + EAR_MARGIN_M
    chin = head.brow_y - float(lm[8, 1]) + 0.045

    # tie: hair behind the neck (ponytail) or a ball on the back of the crown (bun), any view
    pts = np.concatenate([a.points[a.hair] for a in analyses]) if hair_pixels else np.zeros((0, 3))
    pts = pts[~np.isnan(pts).any(1)]
    from .shells import head_frame
    frame = head_frame(head.vertices, head.skin_triangles, lm)
    c = frame.centre
    rel = pts - c
    behind_low = ((pts[:, 1] - head.brow_y < -0.06) & (rel[:, 2] < -0.07) & (np.abs(rel[:, 0]) < 0.05)).sum()
    crown_ball = ((pts[:, 1] - head.brow_y > 0.05) & (rel[:, 2] < -0.03)
                  & (np.linalg.norm(rel, axis=1) > frame.radius + 0.035)).sum()
    tie = None
    if volume < 0.03 and length < ear:
        if crown_ball > 150:
            tie = "bun"
        elif behind_low > 150:
            tie = "ponytail"
    length_class = "above_ears" if length < ear else "to_chin" if length < chin else "to_shoulders"
    if coverage < BALD_COVERAGE:
        length_class = "bald"

    colour = hair_colour(analyses)
    return Attributes(coverage=round(float(coverage), 4), hairline_m=hairline, fringe=bool(fringe),
                      volume_m=round(volume, 4), length_m=round(length, 4), length_class=length_class, tie=tie,
                      colour_linear=None if colour is None else [round(float(x), 5) for x in colour],
                      hair_pixels=hair_pixels, notes=notes)


def _brow_row(view: View, head: Head) -> float:
    """Image row of the brow line's middle in a view."""
    p = head.landmarks68[17:27].mean(axis=0) @ view.model_to_camera[:3, :3].T + view.model_to_camera[:3, 3]
    return float(view.K.fy * p[1] / p[2] + view.K.cy)


def hair_colour(analyses: list[ViewHair]) -> np.ndarray | None:
    """De-lit linear RGB (3,): median of colour / SH irradiance over hair on the head render
    (the scalp's normals light it); with too few such pixels, over all hair pixels under the
    SH's ambient term."""
    lin = np.concatenate([a.on_head_linear for a in analyses])
    irr = np.concatenate([a.on_head_irradiance for a in analyses])
    ok = (irr > 0.05).all(1)
    if ok.sum() >= 50:
        return np.median(lin[ok] / irr[ok], axis=0)
    every = [a.all_linear / np.maximum(a.ambient, 0.05) for a in analyses if len(a.all_linear)]
    if not every or sum(len(e) for e in every) < 50:
        return None
    return np.median(np.concatenate(every), axis=0)
