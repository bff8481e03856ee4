"""RGB-D selfie simulator: renders a capture of a ``SimHead`` with ground truth.

Per frame: pose the head along the protocol trajectory (with blinks and mouth openings when
the head has those shapes), ray-cast head + torso proxy against a background wall, shade the
albedo with 2nd-order spherical-harmonics lighting plus a Blinn-Phong specular lobe, pass the
image through the colour sensor model and the depth through the depth sensor model. Frames
are rendered upright (portrait) and optionally stored in the TrueDepth sensor's landscape
orientation, exactly as a phone would store them.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np

from .. import artefacts
from ..capture.camera import Intrinsics, rotate_image, rotation_matrix
from ..capture.folder import CaptureWriter
from ..progress import progress
from ..geometry import vertex_normals
from ..render.raycast import camera_rays, interpolate, pixel_rays, raycast
from . import sensor as sensors
from . import trajectory
from .scene import SimHead, add_beard, beard_weights

TRUTH_FORMAT = "hifihead.capture-truth/1"

# TrueDepth-like intrinsics for a 480x640 portrait frame (the hifi3dface reference values).
TRUEDEPTH_PORTRAIT = Intrinsics(480, 640, 592.7247, 593.7484, 239.7348, 319.4659)


@dataclass(frozen=True)
class SimConfig:
    protocol: trajectory.Protocol = field(default_factory=trajectory.Protocol)
    color: sensors.ColorSensor = field(default_factory=sensors.ColorSensor)
    depth: sensors.DepthSensor = field(default_factory=sensors.DepthSensor)
    intrinsics: Intrinsics = TRUEDEPTH_PORTRAIT
    landscape: bool = False            # store frames as the sensor does (rotation_to_upright 90)
    specular: float = 0.08             # strength of the specular lobe
    shininess: float = 30.0
    torso: bool = True
    background_m: float = 1.6          # distance of the wall behind the person
    seed: int = 0
    beard_mm: float = 0.0              # > 0: a beard volume this thick in front of the chin (dark)
    smile: float = 0.0                 # > 0: a slight smile (mouthSmile weight) in every frame
    light_seed: int | None = None      # draw the room lighting from this seed instead (all else as `seed`)


def sh_basis(n: np.ndarray) -> np.ndarray:
    """Real spherical harmonics up to order 2 at unit normals (..., 3) -> (..., 9)."""
    x, y, z = n[..., 0], n[..., 1], n[..., 2]
    c0, c1, c2, c3, c4 = 0.282095, 0.488603, 1.092548, 0.315392, 0.546274
    return np.stack([np.full_like(x, c0), c1 * y, c1 * z, c1 * x, c2 * x * y, c2 * y * z,
                     c3 * (3 * z * z - 1), c2 * x * z, c4 * (x * x - y * y)], axis=-1)


def random_lighting(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Room lighting in camera coordinates: SH coefficients (9, 3) (ambient + a soft key light
    from above-front, slightly coloured) and the key light's direction for the specular term."""
    key = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.9, -0.3), -1.0])  # towards the light
    key /= np.linalg.norm(key)
    tint = 1 + rng.uniform(-0.06, 0.06, 3)
    ambient = rng.uniform(0.45, 0.65)
    strength = rng.uniform(0.5, 0.8)
    # irradiance of a clamped-cosine light = ambient + strength * (A0 + A1 n.l + A2 P2(n.l))
    coeffs = np.zeros((9, 3))
    band = np.array([np.pi, 2 * np.pi / 3, np.pi / 4])
    ylm = sh_basis(key)
    for k, l in enumerate([0, 1, 1, 1, 2, 2, 2, 2, 2]):
        coeffs[k] = strength / np.pi * band[l] * ylm[k] * tint
    coeffs[0] += ambient / 0.282095 * tint  # a constant irradiance `ambient`
    return {"sh": coeffs, "key_direction": key}


def _torso(distance_m: float, face_y: float) -> tuple[np.ndarray, np.ndarray]:
    """A shoulders-and-chest proxy (ellipsoid) in camera coordinates, fixed while the head turns."""
    from ..o3d import o3d   # open3d without open3d.ml (hifihead/o3d.py)
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=24)
    v = np.asarray(mesh.vertices) * np.array([0.23, 0.14, 0.13]) + np.array([0.0, face_y + 0.30, distance_m + 0.10])
    return v, np.asarray(mesh.triangles)


def _background(K: Intrinsics, rng: np.random.Generator) -> np.ndarray:
    """A smooth, slightly textured wall (H, W, 3) linear RGB."""
    base = rng.uniform(0.15, 0.6) * (1 + rng.uniform(-0.2, 0.2, 3))
    low = cv2.resize(rng.random((6, 5, 3)).astype(np.float32), (K.width, K.height), interpolation=cv2.INTER_CUBIC)
    return np.clip(base * (0.8 + 0.4 * low), 0, 1).astype(np.float32)


def _sample_texture(tex: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup (M, 3) of a texture (H, W, 3) at UVs (M, 2); row 0 is v = 1, UDIM
    tiles wrap onto the same image."""
    th, tw = tex.shape[:2]
    u = (uv[:, 0] - np.floor(uv[:, 0])) * tw - 0.5
    v = (1.0 - (uv[:, 1] - np.floor(uv[:, 1]))) * th - 0.5
    # cv2.remap wants maps under 32767 rows: lay the M lookups out as rows of 1024
    m = len(u)
    pad = (-m) % 1024
    grid = lambda a: np.pad(a.astype(np.float32), (0, pad)).reshape(-1, 1024)
    out = cv2.remap(tex, grid(u), grid(v), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 3)[:m]


def head_albedo(head: SimHead, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Linear albedo (M, 3) at M head hits: a texture lookup or interpolated vertex colours."""
    out = interpolate(tri, bary, head.vertex_colors[head.triangles])
    tex_id = head.triangle_texture[tri]
    for t, tex in enumerate(head.textures):
        sel = tex_id == t
        if sel.any():
            out[sel] = _sample_texture(tex, interpolate(tri[sel], bary[sel], head.corner_uv))
    return out


def shade(albedo: np.ndarray, normals: np.ndarray, view: np.ndarray, light: dict, cfg: SimConfig) -> np.ndarray:
    """Linear radiance (M, 3) at M pixels: albedo * SH irradiance + a Blinn-Phong highlight.

    normals, view: (M, 3) unit vectors in camera coordinates (view: from the camera)."""
    irradiance = np.clip(sh_basis(normals) @ light["sh"].astype(np.float32), 0, None)
    half = light["key_direction"][None, :].astype(np.float32) - view
    half /= np.maximum(np.linalg.norm(half, axis=-1, keepdims=True), 1e-9)
    spec = np.clip((normals * half).sum(-1), 0, 1) ** cfg.shininess
    return albedo * irradiance + cfg.specular * spec[:, None]


@dataclass
class CapturePlan:
    """Everything decided once per capture; frames are then independent of each other."""

    angles: dict[str, np.ndarray]
    events: dict[str, np.ndarray]
    light: dict[str, np.ndarray]
    wb: np.ndarray
    exposure: float
    blurred: np.ndarray
    background: np.ndarray         # (H*W, 3) lit wall
    face_point: np.ndarray
    pivot: np.ndarray
    torso_v: np.ndarray
    torso_t: np.ndarray
    torso_color: np.ndarray
    rays: np.ndarray               # (H*W, 3) unit viewing rays
    rest_normals: np.ndarray
    camera_rays: Any = None        # the same rays for the ray caster (an Open3D tensor)


def plan_capture(head: SimHead, cfg: SimConfig) -> CapturePlan:
    """What ``cfg`` (its seed, protocol, lighting) decides for the capture of ``head``; each
    frame is then ``render_frame(head, cfg, plan, i)``."""
    rng = np.random.default_rng([cfg.seed, 0])
    K, proto = cfg.intrinsics, cfg.protocol
    angles = trajectory.head_angles(proto, rng)
    events = {k: v for k, v in trajectory.expression_events(proto, rng).items() if k in head.supports}
    light = random_lighting(rng)
    if cfg.light_seed is not None:      # the same capture under another room lighting
        light = random_lighting(np.random.default_rng([cfg.light_seed, 2]))
    wb = 1 + rng.uniform(-cfg.color.wb_jitter, cfg.color.wb_jitter, 3)
    exposure = rng.uniform(0.9, 1.1)
    blurred = rng.random(proto.n_frames) < cfg.color.blur_fraction
    background = _background(K, rng).reshape(-1, 3)
    background *= np.float32(0.6 + 0.4 * light["sh"][0].mean() / light["sh"][0].max())
    lm = head.landmarks68
    face_point = lm.mean(axis=0) if lm is not None else head.vertices[head.face_vertices].mean(axis=0)
    torso_v, torso_t = _torso(proto.distance_m, 0.0) if cfg.torso else (np.zeros((0, 3)), np.zeros((0, 3)))
    rays = pixel_rays(K).reshape(-1, 3)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    return CapturePlan(angles=angles, events=events, light=light, wb=wb, exposure=exposure, blurred=blurred,
                 background=background, face_point=face_point,
                 pivot=face_point - np.array([0.0, 0.03, 0.09]),  # the neck: below and behind the face
                 torso_v=torso_v, torso_t=torso_t.astype(np.int64),
                 torso_color=(0.1 + 0.5 * rng.random(3)).astype(np.float32), rays=rays,
                 rest_normals=vertex_normals(head.vertices, head.triangles), camera_rays=camera_rays(K))


def render_frame(head: SimHead, cfg: SimConfig, plan: CapturePlan, i: int) -> dict[str, Any]:
    """Frame ``i`` (upright): ``color`` (H, W, 3) uint8 sRGB, ``depth`` (H, W) float32 m
    (0 = none), and its ground truth (pose, angles, flags, expression weights).
    Deterministic for (cfg.seed, i), whatever order frames are rendered in."""
    rng = np.random.default_rng([cfg.seed, 1, i])
    K = cfg.intrinsics
    a = plan.angles
    weights = _with_smile({k: float(v[i]) for k, v in plan.events.items()}, cfg.smile)
    if any(weights.values()):
        verts = head.shape(weights)
        normals_model = vertex_normals(verts, head.triangles)
    else:
        verts, normals_model = head.vertices, plan.rest_normals
    T = trajectory.model_to_camera(a["yaw"][i], a["pitch"][i], a["roll"][i], a["distance"][i],
                                   plan.pivot, plan.face_point)
    beard = None
    if cfg.beard_mm > 0 and head.landmarks68 is not None:
        beard = beard_weights(verts, head.landmarks68, head.face_vertices)
        verts = add_beard(verts, normals_model, beard, cfg.beard_mm * 1e-3)
        normals_model = vertex_normals(verts, head.triangles)
    v_cam = verts @ T[:3, :3].T + T[:3, 3]
    n_cam = (normals_model @ T[:3, :3].T).astype(np.float32)
    n_head = len(head.triangles)
    hair = head.hair
    if hair is not None:  # rigid on the skull, between the head and the torso in the triangle list
        v_hair = hair.vertices @ T[:3, :3].T + T[:3, 3]
        n_hair_cam = (hair.normals @ T[:3, :3].T).astype(np.float32)
        frags = raycast(np.concatenate([v_cam, v_hair, plan.torso_v]),
                        np.concatenate([head.triangles, hair.triangles + len(v_cam),
                                        plan.torso_t + len(v_cam) + len(v_hair)]), K, plan.camera_rays)
        pix, tri, bary = frags.hits()
        on_hair = (tri >= n_head) & (tri < n_head + len(hair.triangles))
        tri = np.where(tri >= n_head + len(hair.triangles), tri - len(hair.triangles), tri)
    else:
        frags = raycast(np.concatenate([v_cam, plan.torso_v]),
                        np.concatenate([head.triangles, plan.torso_t + len(v_cam)]), K, plan.camera_rays)
        pix, tri, bary = frags.hits()
        on_hair = np.zeros(len(tri), bool)
    on_head = (tri < n_head) & ~on_hair
    on_torso = (tri >= n_head) & ~on_hair

    normals = np.empty((len(pix), 3), np.float32)
    normals[on_head] = interpolate(tri[on_head], bary[on_head], n_cam[head.triangles])
    if on_torso.any():  # torso: flat shading is fine for a proxy
        tv = plan.torso_v[plan.torso_t[tri[on_torso] - n_head]]
        normals[on_torso] = np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0])
    if on_hair.any():
        hair_tri = hair.triangles[tri[on_hair] - n_head]
        normals[on_hair] = interpolate(np.arange(len(hair_tri)), bary[on_hair], n_hair_cam[hair_tri])
    normals /= np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-9)
    albedo = np.empty((len(pix), 3), np.float32)
    albedo[on_head] = head_albedo(head, tri[on_head], bary[on_head])
    if beard is not None:
        albedo[on_head] = _beard_albedo(albedo[on_head], interpolate(tri[on_head], bary[on_head], beard[head.triangles][..., None])[:, 0])
    albedo[on_torso] = plan.torso_color
    if on_hair.any():
        albedo[on_hair] = interpolate(np.arange(len(hair_tri)), bary[on_hair], hair.colors[hair_tri])
    radiance = plan.background.copy()
    radiance[pix] = shade(albedo, normals, plan.rays[pix], plan.light, cfg)

    blur = (rng.uniform(*cfg.color.blur_length_px), rng.uniform(0, 180)) if plan.blurred[i] else None
    exposure = plan.exposure * (1 + rng.uniform(-cfg.color.exposure_jitter, cfg.color.exposure_jitter))
    color = sensors.expose(radiance.reshape(K.height, K.width, 3), plan.wb, exposure, cfg.color, rng, blur)

    depth = frags.depth.copy()
    depth[~frags.mask] = cfg.background_m  # the wall: beyond the sensor's range
    cos = np.ones(K.height * K.width, np.float32)
    cos[pix] = np.abs((normals * plan.rays[pix]).sum(-1))
    depth = sensors.degrade_depth(depth, cos.reshape(K.height, K.width), cfg.depth, rng)

    yaw, pitch, roll = trajectory.angles_from_rotation(T[:3, :3])
    eyes_closed = weights.get("eyeBlink", 0.0) > 0.5 and _eyes_covered(head, T, K, tri[on_head], plan)
    extra = {}
    if hair is not None:
        mask = np.zeros(K.height * K.width, bool)
        mask[pix[on_hair]] = True
        extra["hair_mask"] = mask.reshape(K.height, K.width)
    return {**extra,
        "index": i, "timestamp": float(a["timestamp"][i]), "color": color, "depth": depth,
        "model_to_camera": T, "yaw_deg": yaw, "pitch_deg": pitch, "roll_deg": roll,
        "distance_m": float(a["distance"][i]), "blurred": bool(plan.blurred[i]),
        "eyes_closed": eyes_closed, "mouth_open": weights.get("jawOpen", 0.0) > 0.25,
        "expression": {k: round(v, 4) for k, v in weights.items() if v > 0},
    }


def _with_smile(weights: dict[str, float], smile: float) -> dict[str, float]:
    """Expression weights with mouthSmile raised to at least ``smile`` (0: unchanged)."""
    if smile <= 0:
        return weights
    return {**weights, "mouthSmile": max(smile, weights.get("mouthSmile", 0.0))}


def _beard_albedo(albedo: np.ndarray, coverage: np.ndarray) -> np.ndarray:
    """Skin albedo (M, 3) blended towards dark brown hair by coverage (M,)."""
    hair = np.array([0.05, 0.035, 0.025], np.float32)
    c = np.clip(coverage, 0, 1)[:, None].astype(np.float32)
    return albedo * (1 - c) + hair * c


def _eyes_covered(head: SimHead, T: np.ndarray, K: Intrinsics, seen: np.ndarray, plan: CapturePlan,
                  visible_max: float = 0.25) -> bool:
    """Whether the lids hide the eyes: at most ``visible_max`` of the eyeball pixels that the
    same pose shows with open eyes are visible. ICT's blink shape is identity-independent,
    so on some identities a full blink leaves the iris showing; the ground truth says what
    the image shows, not what the blendshape weight intended."""
    if head.eye_triangles is None:
        return True
    closed = int(head.eye_triangles[seen].sum())
    v_open = head.vertices @ T[:3, :3].T + T[:3, 3]
    frags = raycast(v_open, head.triangles, K, plan.camera_rays)
    _, tri_open, _ = frags.hits()
    opened = int(head.eye_triangles[tri_open].sum())
    return opened == 0 or closed <= visible_max * opened


_WORKER: tuple | None = None


def _worker_init(head: SimHead, cfg: SimConfig, plan: CapturePlan) -> None:
    global _WORKER
    _WORKER = (head, cfg, plan)


def _worker_frame(i: int) -> dict[str, Any]:
    return render_frame(*_WORKER, i)


def simulate(head: SimHead, cfg: SimConfig, workers: int = 1) -> Iterator[dict[str, Any]]:
    """Render the capture frame by frame, in order, on ``workers`` processes."""
    plan = plan_capture(head, cfg)
    n = cfg.protocol.n_frames
    if workers <= 1:
        for i in range(n):
            yield render_frame(head, cfg, plan, i)
        return
    from ..parallel import process_pool
    # fork where safe: workers inherit the head's arrays instead of unpickling copies
    with process_pool(workers, _worker_init, (head, cfg, plan)) as pool:
        yield from pool.map(_worker_frame, range(n), chunksize=4)


def write_capture(head: SimHead, cfg: SimConfig, capture_dir: Path, truth_dir: Path,
                  r3d_path: Path | None = None, workers: int = 1) -> tuple[Path, Path]:
    """Simulate and write the canonical capture folder and, separately, its ground truth.

    With ``cfg.landscape`` the stored frames are turned 90 degrees counter-clockwise, as the
    TrueDepth sensor stores a portrait selfie; ``rotation_to_upright`` is then 90 and poses
    and intrinsics refer to the stored frames. ``r3d_path`` also writes a Record3D file.
    """
    store_rot = 270 if cfg.landscape else 0       # upright -> stored
    to_upright = (360 - store_rot) % 360
    K_store = cfg.intrinsics.rotated(store_rot)
    P = np.eye(4)
    P[:3, :3] = rotation_matrix(store_rot)
    frames_truth = []
    hair_masks: list[np.ndarray] = []
    r3d_frames = [] if r3d_path is not None else None
    source = {"kind": "simulated", "path": str(head.source), "camera": "truedepth"}
    with CaptureWriter(capture_dir, source=source, mode="video") as w:
        w.set_cameras(K_store, K_store, rotation_to_upright=to_upright)
        for f in progress(simulate(head, cfg, workers), desc="simulating capture", total=cfg.protocol.n_frames):
            color = rotate_image(f["color"], store_rot)
            depth = rotate_image(f["depth"], store_rot)
            ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(color, cv2.COLOR_RGB2BGR),
                                    [cv2.IMWRITE_JPEG_QUALITY, cfg.color.jpeg_quality])
            w.add_frame(jpeg.tobytes(), depth, f["timestamp"], source=f"simulated frame {f['index']}")
            if r3d_frames is not None:
                r3d_frames.append((jpeg.tobytes(), depth))
            truth = {k: v for k, v in f.items() if k not in ("color", "depth", "hair_mask")}
            if "hair_mask" in f:
                hair_masks.append(rotate_image(f["hair_mask"].astype(np.uint8) * 255, store_rot))
            truth["model_to_camera"] = (P @ f["model_to_camera"]).reshape(-1).tolist()
            frames_truth.append(truth)
        w.finish()
    if r3d_frames is not None:
        from ..capture.record3d import write_r3d
        write_r3d(r3d_path, iter(r3d_frames), K_store.matrix, cfg.protocol.fps, camera_type=1)
    _write_truth(head, cfg, truth_dir, capture_dir, K_store, to_upright, frames_truth, hair_masks)
    return capture_dir, truth_dir


def _write_truth(head: SimHead, cfg: SimConfig, truth_dir: Path, capture_dir: Path, K: Intrinsics,
                 to_upright: int, frames: list[dict], hair_masks: list[np.ndarray] = ()) -> None:
    with artefacts.atomic_dir(truth_dir) as tmp:
        hair = None
        if head.hair is None and head.hair_style is not None:
            hair = {"style": head.hair_style, "length_class": "bald", "colour_linear": None, "masks": None}
        if head.hair is not None:  # the style label, colour and per-frame masks (stored orientation)
            hair = {**head.hair.truth(), "masks": "hair_masks/{index:06d}.png"}
            (tmp / "hair_masks").mkdir()
            for f, m in zip(frames, hair_masks):
                artefacts.write_image(tmp / "hair_masks" / f"{f['index']:06d}.png", m)
        artefacts.write_ply(tmp / "mesh.ply", head.vertices, head.triangles)
        (tmp / "face_vertices.json").write_text(json.dumps([int(i) for i in head.face_vertices]))
        albedo = None
        if head.albedo_path is not None:
            albedo = "albedo.exr"
            artefacts.write_exr(tmp / albedo, artefacts.read_exr(head.albedo_path), half=True)
        truth = {
            "capture": os.path.relpath(capture_dir, truth_dir),
            "head": {"kind": head.kind, "source": head.source, "topology": head.topology},
            "mesh": "mesh.ply",
            "landmarks68": head.landmarks68.tolist() if head.landmarks68 is not None else None,
            "face_vertices": "face_vertices.json",
            "albedo": albedo, "albedo_uv_tile": 0,
            "intrinsics": K.to_json(), "rotation_to_upright": to_upright,
            "seed": cfg.seed, "light_seed": cfg.light_seed, "n_vertices": len(head.vertices),
            "frames": frames,
        }
        if hair is not None:
            truth["hair"] = hair
        artefacts.write_json(tmp / "truth.json", truth, TRUTH_FORMAT)
