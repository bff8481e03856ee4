"""Still photos of heads for the likeness evaluation (``score.likeness``).

Two kinds of image: a *capture photo* (one near-frontal frame of a simulated selfie capture,
through the simulator's sensor model and JPEG, like the photos a fit sees) and a *still
render* (a noise-free image of a mesh + albedo at a given pose under a given lighting, the
way a reconstruction is shown). Fits carry no eye, teeth or back-of-head colours, so
``generic_head`` gives every reconstruction the same fixed ones: only shape and face albedo
differ between two still renders.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..capture.camera import Intrinsics
from ..color import srgb_encode
from ..geometry import vertex_normals
from ..model.package import MorphableModel
from ..render.raycast import interpolate, pixel_rays, raycast
from ..synth import parts, simulator
from ..synth.scene import SimHead, head_from_model

# one fixed eye for every reconstruction (a brown iris, mid-sized pupil)
GENERIC_EYE = parts.EyeParams(iris_name="brown", iris_rgb=parts.IRIS_COLORS["brown"], pupil_fraction=0.38,
                              streaks=0.25, limbal_ring=0.5, streak_phase=(0.0, 1.0), sclera_rgb=(0.64, 0.60, 0.55))
# the lighting of every still render: simulator.random_lighting drawn from this seed
STILL_LIGHT_SEED = 20261217


def still_lighting() -> dict[str, np.ndarray]:
    """The fixed room lighting of still renders (``simulator.random_lighting`` form)."""
    return simulator.random_lighting(np.random.default_rng([STILL_LIGHT_SEED, 2]))


def generic_head(model: MorphableModel, vertices: np.ndarray, albedo: np.ndarray, source: str) -> SimHead:
    """A head in the model's topology (vertices (N, 3) m, model frame) with the face albedo
    (R, R, 3) linear of UV tile 0, and fixed colours everywhere else: skin outside the map =
    the map's median, the eyes ``GENERIC_EYE``, mouth and teeth fixed."""
    skin = np.median(albedo.reshape(-1, 3), axis=0).astype(np.float32)
    colours = np.tile(skin, (model.n_vertices, 1))
    fixed = {"mouth_socket": (0.12, 0.025, 0.022), "gums_tongue": (0.42, 0.11, 0.10), "teeth": (0.62, 0.55, 0.43)}
    for p, name in enumerate(model.part_names):
        if name in fixed:
            colours[np.unique(model.triangles[model.triangle_part == p])] = fixed[name]
    for idx, col in parts.eye_vertex_colors(model, GENERIC_EYE).values():
        colours[idx] = col
    return head_from_model(model, vertices, albedo, {}, tuple(skin), "reconstruction", source, vertex_colors=colours)


def still_render(head: SimHead, model_to_camera: np.ndarray, K: Intrinsics, light: dict[str, np.ndarray],
                 background: float = 0.3) -> np.ndarray:
    """(H, W, 3) uint8 sRGB: the head alone at model_to_camera (4, 4) (model -> OpenCV camera)
    in front of a flat grey, shaded like the simulator (SH irradiance + a specular lobe),
    without sensor noise."""
    T = np.asarray(model_to_camera, np.float64)
    v_cam = head.vertices @ T[:3, :3].T + T[:3, 3]
    n_cam = (vertex_normals(head.vertices, head.triangles) @ T[:3, :3].T).astype(np.float32)
    pix, tri, bary = raycast(v_cam, head.triangles, K).hits()
    normals = interpolate(tri, bary, n_cam[head.triangles])
    normals /= np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-9)
    rays = pixel_rays(K).reshape(-1, 3)[pix]
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    radiance = np.full((K.height * K.width, 3), background, np.float32)
    radiance[pix] = simulator.shade(simulator.head_albedo(head, tri, bary), normals, rays.astype(np.float32),
                                     light, simulator.SimConfig())
    img = srgb_encode(np.clip(radiance, 0, 1)).reshape(K.height, K.width, 3)
    return np.round(img * 255).astype(np.uint8)


def frontal_pose(head: SimHead, distance_m: float = 0.45) -> np.ndarray:
    """(4, 4) model -> OpenCV camera: the head looking straight into the camera, the centre of
    its 68 landmarks on the optical axis at ``distance_m``."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])      # model: y up, z out of the face
    T[:3, 3] = -T[:3, :3] @ head.landmarks68.mean(axis=0) + [0.0, 0.0, distance_m]
    return T


def capture_photo(head: SimHead, seed: int, frames: range = range(0, 20)) -> tuple[np.ndarray, int, np.ndarray]:
    """One frame of the simulated capture of ``head`` with ``seed`` (its trajectory, room
    lighting, background, white balance): the most frontal of ``frames`` that is sharp and
    shows no blink or open mouth, rendered as ``hifihead synth capture`` renders it and
    JPEG-coded like its frames. Returns ((H, W, 3) uint8 sRGB upright, frame index, its
    (4, 4) model -> camera pose)."""
    cfg = simulator.SimConfig(seed=seed)
    plan = simulator.plan_capture(head, cfg)
    i = np.array(list(frames))
    calm = ~plan.blurred[i]
    for weights in plan.events.values():
        calm &= weights[i] < 0.05
    if not calm.any():
        calm[:] = True
    turn = np.abs(plan.angles["yaw"][i]) + np.abs(plan.angles["pitch"][i])
    best = int(i[calm][np.argmin(turn[calm])])
    frame = simulator.render_frame(head, cfg, plan, best)
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(frame["color"], cv2.COLOR_RGB2BGR),
                            [cv2.IMWRITE_JPEG_QUALITY, cfg.color.jpeg_quality])
    return cv2.cvtColor(cv2.imdecode(jpeg, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB), best, frame["model_to_camera"]
