"""Settings of the optimize stage: one dataclass with the defaults, filled from the
``optimize:`` section of a YAML config and ``KEY=VALUE`` overrides with dotted keys."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import yaml


# the mouth and cheek shapes a slight smile moves (ARKit names, as the ICT model has them)
ABSORB_EXPRESSIONS = ("mouthSmile_L", "mouthSmile_R", "cheekSquint_L", "cheekSquint_R", "mouthStretch_L",
                      "mouthStretch_R", "mouthDimple_L", "mouthDimple_R")


@dataclass
class Weights:
    """Loss weights (0 switches a term off). Units: see ``fitting.losses``."""

    rgb: float = 20.0            # l2,1 linear-RGB residual, mean over photo-mask pixels
    depth: float = 3.0           # truncated robust |dz| in mm (l1), or squared mm (l2), mean over valid face pixels
    identity: float = 0.5        # ||psi(I) - psi(R)||^2 = 2 (1 - cos) of the front view
    landmarks: float = 0.02      # weighted mean squared px (300-px crop)
    shape_reg: float = 0.001     # ||identity coefficients||^2 (one std per mode)
    albedo_reg: float = 0.001    # ||albedo coefficients||^2
    expression_reg: float = 0.1  # ||expression weights||^2 (when expressions are on)


@dataclass
class Refine:
    """The depth refinement after the Adam loop (``fitting.depth_refine``): identity and a rigid
    correction fitted to the views' fused depth by robust point-to-plane Gauss-Newton."""

    iterations: int = 10                 # 0 switches it off (converges in ~10 on the evaluation captures)
    views_move: bool = False             # each view's depth also gets its own rigid correction (front
                                         # fixed): for views Adam left misaligned; neutral on the
                                         # evaluation captures (mean after ICP +0.001 / +0.005 / -0.005 mm)
    tolerance: float = 0.003             # stop when the mean depth residual changes less (relative)
    coarse_iterations: int = 3           # steps before those on every coarse_stride-th depth sample only
    coarse_stride: int = 4               # (weighted that much more): the first steps from fit-init move the
                                         # face millimetres; same fit, -1.2 CPU s on the demo (0 or 1: off)
    feature_weight: float = 3.0          # nose, mouth and eye regions count this much (1 = uniform)
    l1_delta_mm: float = 0.5             # IRLS towards L1 beyond this residual
    reverse_weight: float = 0.25         # model -> depth pairs relative to depth -> model
    sigma_mm: float = 0.5                # ridge prior sigma^2 ||c||^2
    voxel_mm: float = 0.7                # one depth sample per cube of this side
    max_distance_mm: float = 10.0        # pairs farther apart do not count
    crop_mm: float = 20.0                # depth kept within this of the placed face region
    outlier_k: float = 3.0               # Geman-McClure scale = this x max(depth noise, residual MAD), when
                                         # facial hair was found; 0: L1 weights only (on eval-test
                                         # pop5000-00 without hair it let a region stay 13 mm off)
    hair_margin_mm: float = 5.0          # model vertices this close to ones under facial hair get no pairs
    hair_bound_mm: float = 15.0          # ... and those this close one-sided pairs: the depth there is only
                                         # an outer bound of the skin (hair the mask missed, e.g. over the
                                         # lips it leaves out, stands in front); 0: two-sided pairs
    hair_rounds: int = 2                 # with facial hair: fits, each finding the hair's vertices at the
                                         # last one's pose (1: at the start's; fit-init can be 9 mm off)
    expression_sigma_mm: float = 5.0     # prior sigma of the expression weights fitted with the identity
                                         # (when expressions are on; 10 x sigma_mm as Adam's 100 x weight)
    terrace_blur: bool = True            # views whose depth quality found terraces: their grid and blur are
                                         # estimated and forward-modelled (fitting/terrace_blur.py, test
                                         # scene 0.47 -> 0.17 mm); depth without terraces is never touched
    terrace_blur_passes: int = 4         # solves with the forward model after the first (3 / 4 / 5: 0.151 /
                                         # 0.172 / 0.173 mm; 2: 0.217)
    terrace_blur_near_mm: float = 5.0    # the blur is estimated on depth this close to the placed model
    terrace_blur_quantised: bool = True  # the terraces too: d ~ G * Q(z_model) (false: d ~ G * z_model)
    terrace_model_normals: bool = True   # terraced views' samples paired along the model's normal (their own
                                         # normals follow the terraces)


@dataclass
class VertexRefine:
    """The per-vertex refinement after the depth refinement (``fitting.vertex_refine``): an
    identity offset along the normals toward the fused depth, thin-plate regularised."""

    enabled: bool = True                 # --no-vertex-refine / vertex_refine.enabled=false switch it off
    iterations: int = 3                  # IRLS / Gauss-Newton steps (closest points re-paired each; 4: same score)
    smooth: float = 15.0                 # weight of |L h|^2 (L: degree-normalised graph Laplacian, h in mm)
                                         # (15 with reverse_weight 0 and max_distance_mm 1.5: tuned on 6
                                         # seed-4000 heads, combined basis; docs/fitting-evaluation.md)
    ridge: float = 0.3                   # weight of |h|^2 (mm^2): holds the offset where the depth says little
                                         # (tuned on 2 seed-4000 heads: 0.01 / 0.1 / 0.3 / 1 / 3)
    l1_delta_mm: float = 0.3             # IRLS towards L1 beyond this residual
    reverse_weight: float = 0.0          # vertex -> depth pairs relative to depth -> model (0: off; they pull
                                         # the walls no view sees, lip seam and nostrils, onto the depth)
    voxel_mm: float = 0.5                # one depth sample per cube of this side
    max_distance_mm: float = 1.5         # pairs farther apart do not count
    crop_mm: float = 10.0                # depth kept within this of the placed face
    cg_tolerance: float = 1e-6           # relative residual of each linear solve
    move_views: bool = True              # solve a rigid correction of every view but the front, jointly
    pose_ridge: float = 1.0              # weight of |correction|^2 (rad^2, mm^2), > 0: conditioning only
    prior_noise_mm: float = 0.3          # smooth and ridge were tuned on views of this estimated depth
                                         # noise (one frame each); cleaner depth (temporally fused)
                                         # scales both by (median noise / this)^2, never above 1; 0: off
    filter_blur: bool = True             # forward-model the blur of the filter select-frames applied to each
                                         # view's depth (views.json depth_blur_px): data corrected by
                                         # z_m - G * z_m of the basis shape (false: off)


@dataclass
class GeometryFirst:
    """The default schedule (``fitting.optimize.optimise_geometry_first``): the depth
    refinement's Gauss-Newton fits the identity and every view's pose to the fused depth
    from fit-init's start (``refine`` settings, each view's pose free), then albedo and light
    are solved on that fixed geometry (alternating IRLS, ``fitting.appearance``) and polished by
    a short Adam phase with the whole objective. ``enabled: false``: the joint Adam loop of
    ``iterations`` steps, then the refinement (the schedule before issue 14; single views with
    expressions and fits without depth always take it, captures with facial hair with
    ``facial_hair: false``)."""

    enabled: bool = True
    solve_iterations: int = 4            # alternating light / albedo IRLS solves
    iterations: int = 20                 # Adam steps on albedo and light, every loss term
    lr_scale: float = 0.2                # their learning rates: lr and sh_lr x this (a polish
                                         # from the solved optimum, not a search)
    identity_every: int = 10             # identity-network gradient refreshed every k steps
    facial_hair: bool = True             # also when facial hair was found (with refine.hair_bound_mm
                                         # 0 the chin settled on the beard: test scene 1.68 mm)
    worker: bool = True                  # the geometry (Gauss-Newton, then the vertex refinement) in a
                                         # second process beside torch's import and the appearance
                                         # (fitting/geometry_worker.py; false: all in one process)


@dataclass
class SingleView:
    """What changes when only one view exists (a Portrait still): nothing but that view's noisy
    depth constrains the shape, so the prior and the landmarks count more and a slight
    expression is absorbed (``fitting.optimize.single_view_settings``). Tuned on the real
    TrueDepth portrait (docs/real-captures.md)."""

    expressions: list[str] = field(default_factory=lambda: ["jawOpen", "mouthSmile_L", "mouthSmile_R"])
    prior: float = 40.0                  # shape prior (shape_reg, refine sigma^2) x this
    landmarks: float = 0.3               # landmark weight (multiview default 0.02)
    identity: float = 2.0                # identity weight (multiview default 0.5)
    identity_every: int = 10


@dataclass
class Settings:
    iterations: int = 150                # joint Adam steps (geometry_first.enabled false, or no depth)
    lr: float = 0.05                     # Adam, coefficients (paper)
    lr_decay: float = 0.9                # x this every lr_decay_every steps (paper)
    lr_decay_every: int = 10
    rotation_lr: float = 0.001           # rad per step
    translation_lr: float = 0.0003       # metres per step
    sh_lr: float = 0.02
    grad_clip: float = 1.0               # element-wise, as the reference code
    crop_size: int = 300                 # loss resolution (paper: 300)
    crop_scale: float = 1.35             # crop side / landmark box side
    views: list[str] | None = None       # groups to use (None = all present)
    weights: Weights = field(default_factory=Weights)
    refine: Refine = field(default_factory=Refine)
    vertex_refine: VertexRefine = field(default_factory=VertexRefine)
    depth_mask_grow: float = 0.04        # depth loss: face oval dilated by this x crop size (the
                                         # oval runs inside the jaw outline; 0.08 hurt the nose)
    depth_clip_mm2: dict[str, float] = field(default_factory=lambda: {"default": 16.0, "up": 4.0})
    depth_norm: str = "l1"               # l1: robust |dz| truncated at sqrt(clip); l2: the paper's
                                         # truncated squared error (l1 at weight 3 scored 5-10 % lower
                                         # mean error on all four evaluation captures)
    landmark_inner_weight: float = 50.0  # eyes, nose, mouth (paper); others 1
    mediapipe_weight: float = 0.5        # dense MediaPipe points relative to the 68
    mediapipe_max_spread_mm: float = 4.0 # table points less consistent than this are left out
    contour_weight: float = 1.0
    contour_gate: float = 0.08           # fraction of the crop size
    refresh_every: int = 10              # contour re-match and landmark visibility
    identity_every: int = 30             # identity gradient recomputed every k steps, reused between
    identity_network: str = "sface"
    identity_optional: bool = False      # true: run without the identity loss (noted in optimize.json)
                                         # when its network cannot be loaded; false: that is an error
    report_identity: bool = True         # cosine input vs render in optimize.json even without the loss
    expressions: list[str] = field(default_factory=list)   # e.g. [jawOpen, mouthSmile_L, mouthSmile_R]
    absorb_expressions: list[str] = field(default_factory=lambda: list(ABSORB_EXPRESSIONS))
                                         # with several views and no `expressions`: these absorb a slight
                                         # expression in the capture (prior weights.expression_reg); [] = off
    absorb_smile_weight: float = 0.2     # ... when the mouthSmile weight the front landmarks show
                                         # (optimize.smile_score) exceeds this (neutral captures measure
                                         # <= 0.13, a 0.3 smile 0.30-0.45)
    shape_components: int | None = None  # None = all of the package's modes
    albedo_components: int | None = None
    albedo_resolution: int = 256         # albedo map size during the optimisation
    depth_noise_reference_mm: float = 0.4   # MAP weighting (fitting.quality.depth_weight): a view's
                                         # depth term is scaled by ref^2 / (ref^2 + noise beyond ref ^2
                                         # + correlation x step^2 / 12), the refinement's prior by
                                         # sigma / ref (the weights were tuned on depth of 0.27-0.36 mm)
    facial_hair: bool = True             # beard/moustache pixels left out of the depth and RGB losses
    facial_hair_margin: float = 0.03     # ... grown by this x crop size (the mask stops short of the
                                         # hair's edge, where the volume is thin but not skin)
    single_view: SingleView = field(default_factory=lambda: SingleView())
    geometry_first: GeometryFirst = field(default_factory=GeometryFirst)
    device: str = "auto"                 # auto | cpu | cuda
    threads: int = 1                     # torch CPU threads (0 = torch's default; on a shared 2-core
                                         # machine 2 OpenMP threads ran 2-5x slower than 1); with 1,
                                         # numpy's BLAS also runs on one thread (its two spun: the
                                         # depth refinement took 2x the CPU seconds)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _coerce(value: Any, default: Any, key: str) -> Any:
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        raise ValueError(f"{key}: expected true/false, got {value!r}")
    if isinstance(default, int) and not isinstance(default, bool):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise ValueError(f"{key}: expected an integer, got {value!r}")
    if isinstance(default, float):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ValueError(f"{key}: expected a number, got {value!r}")
    if isinstance(default, str):
        if isinstance(value, str):
            return value
        raise ValueError(f"{key}: expected a string, got {value!r}")
    return value


_NULLABLE_INT = {"shape_components", "albedo_components"}


def _apply(obj: Any, data: dict, prefix: str = "") -> None:
    names = {f.name: f for f in dataclasses.fields(obj)}
    for k, v in data.items():
        key = f"{prefix}{k}"
        if k not in names:
            raise ValueError(f"unknown setting {key!r}")
        cur = getattr(obj, k)
        if dataclasses.is_dataclass(cur):
            if not isinstance(v, dict):
                raise ValueError(f"{key}: expected a mapping")
            _apply(cur, v, key + ".")
        elif k in ("views", "expressions", "absorb_expressions"):
            if v is None and k == "views":
                setattr(obj, k, None)
            elif isinstance(v, str):
                setattr(obj, k, [s.strip() for s in v.split(",") if s.strip()])
            elif isinstance(v, list) and all(isinstance(s, str) for s in v):
                setattr(obj, k, list(v))
            else:
                raise ValueError(f"{key}: expected a list of names or a comma-separated string")
        elif k == "depth_clip_mm2":
            if isinstance(v, (int, float)):
                v = {"default": float(v)}
            if not isinstance(v, dict) or not all(isinstance(x, (int, float)) and x > 0 for x in v.values()):
                raise ValueError(f"{key}: expected group -> positive number")
            setattr(obj, k, {**cur, **{str(g): float(x) for g, x in v.items()}})
        elif k in _NULLABLE_INT:
            setattr(obj, k, None if v is None else _coerce(v, 0, key))
        else:
            setattr(obj, k, _coerce(v, cur, key))


def _nest(dotted: dict[str, Any]) -> dict:
    out: dict = {}
    for key, v in dotted.items():
        parts = key.split(".")
        d = out
        for p in parts[:-1]:
            d = d.setdefault(p, {})
            if not isinstance(d, dict):
                raise ValueError(f"{key}: {p} is not a mapping")
        d[parts[-1]] = v
    return out


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """['weights.identity=0', 'views=front'] -> nested dict (values parsed as YAML scalars)."""
    flat = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"expected KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        flat[k.strip()] = yaml.safe_load(v) if v.strip() else None
    return _nest(flat)


def make(config: dict | None = None, overrides: dict | None = None) -> Settings:
    """Defaults, then the ``optimize:`` mapping ``config``, then ``overrides``; validated."""
    s = Settings()
    for d in (config or {}), (overrides or {}):
        _apply(s, d)
    if s.iterations < 0 or s.crop_size < 32 or s.refresh_every < 1 or s.identity_every < 1 or s.lr_decay_every < 1:
        raise ValueError("iterations >= 0, crop_size >= 32, refresh_every, identity_every, lr_decay_every >= 1")
    if any(getattr(s.weights, f.name) < 0 for f in dataclasses.fields(s.weights)):
        raise ValueError("weights must be >= 0")
    r = s.refine
    if r.iterations < 0 or r.tolerance < 0 or r.feature_weight <= 0 or r.l1_delta_mm <= 0 or r.reverse_weight < 0 or r.sigma_mm < 0 \
            or r.voxel_mm <= 0 or r.max_distance_mm <= 0 or r.crop_mm <= 0 or r.outlier_k < 0 or r.hair_margin_mm < 0 \
            or r.hair_bound_mm < 0 or r.hair_rounds < 1 or r.expression_sigma_mm <= 0 or s.facial_hair_margin < 0 \
            or r.coarse_iterations < 0 or r.coarse_stride < 1:
        raise ValueError("refine: iterations, tolerance, reverse_weight, sigma_mm, outlier_k, hair_margin_mm, "
                         "hair_bound_mm, coarse_iterations >= 0; hair_rounds, coarse_stride >= 1; the other values > 0; "
                         "facial_hair_margin >= 0")
    vr = s.vertex_refine
    if vr.iterations < 1 or vr.smooth < 0 or vr.ridge < 0 or vr.l1_delta_mm <= 0 or vr.reverse_weight < 0 \
            or vr.voxel_mm <= 0 or vr.max_distance_mm <= 0 or vr.crop_mm <= 0 or vr.pose_ridge <= 0:
        raise ValueError("vertex_refine: iterations >= 1, smooth, ridge, reverse_weight >= 0; the other values > 0")
    if s.depth_norm not in ("l1", "l2"):
        raise ValueError(f"depth_norm: expected l1 or l2, got {s.depth_norm!r}")
    sv = s.single_view
    if s.depth_noise_reference_mm <= 0 or sv.prior <= 0 or sv.landmarks < 0 or sv.identity < 0 or sv.identity_every < 1:
        raise ValueError("depth_noise_reference_mm, single_view.prior > 0; single_view weights >= 0; identity_every >= 1")
    gf = s.geometry_first
    if gf.solve_iterations < 0 or gf.iterations < 0 or gf.lr_scale <= 0 or gf.identity_every < 1:
        raise ValueError("geometry_first: solve_iterations, iterations >= 0, lr_scale > 0, identity_every >= 1")
    if s.device not in ("auto", "cpu", "cuda"):
        raise ValueError(f"device: expected auto, cpu or cuda, got {s.device!r}")
    return s
