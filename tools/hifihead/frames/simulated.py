"""Face-like simulator heads for frame-selection tests, benchmarks and the correspondence script.

A landmark detector needs something face-like to lock on to: lips, brows and eyes that stand
out from the skin. ``face_like_head`` paints them procedurally on the model's face UV tile
(anatomy from the Multi-PIE landmarks of the mean shape), which is enough for MediaPipe
FaceMesh on the simulator's renderings. It is a stand-in until the population heads of
``hifihead synth heads`` (2K skin textures) are available; nothing in the stage depends on it.
"""

from __future__ import annotations

import numpy as np

from ..model.package import MorphableModel
from ..synth import anatomy
from ..synth.face_uv import build_face_uv
from ..synth.heads import part_vertices, per_model_cache
from ..synth.scene import SimHead, head_from_model

SKIN_TONES = ((0.55, 0.38, 0.30), (0.42, 0.27, 0.19), (0.62, 0.47, 0.40), (0.30, 0.18, 0.12))
PART_COLORS = {
    "iris_left": (0.08, 0.12, 0.25), "iris_right": (0.08, 0.12, 0.25),
    "sclera_left": (0.75, 0.74, 0.70), "sclera_right": (0.75, 0.74, 0.70),
    "teeth": (0.75, 0.72, 0.62), "mouth_socket": (0.25, 0.05, 0.05), "gums_tongue": (0.45, 0.12, 0.12),
    "eyelashes_left": (0.02, 0.015, 0.01), "eyelashes_right": (0.02, 0.015, 0.01),
}


def _feature_maps(model: MorphableModel, resolution: int) -> dict[str, np.ndarray]:
    """Soft (R, R) weights of lips, brows and the eyelid margin on the face tile (cached)."""
    def make():
        space = build_face_uv(model, resolution)
        p = space.position
        lm = space.landmarks_mm
        lips = anatomy.lips(space, blur_mm=0.8)
        dy = p[..., 1] - anatomy.brow_line_y(space)
        ax = np.abs(p[..., 0])
        inner, outer = abs(lm[21, 0]) - 2.0, abs(lm[17, 0]) + 2.0
        across = anatomy.smoothstep(inner - 3.0, inner + 1.0, ax) * anatomy.smoothstep(outer + 2.0, outer - 4.0, ax)
        brows = anatomy.smoothstep(5.0, 2.0, np.abs(dy + 1.0)) * across * (p[..., 2] > lm[17, 2] - 15.0)
        lids = np.zeros_like(lips)
        for side in (anatomy.RIGHT, anatomy.LEFT):
            c = lm[anatomy.EYE[side]].mean(axis=0)
            lids = np.maximum(lids, anatomy.blob(space, c, 5.0, (2.2, 1.2, 1.5)))
        return {"lips": lips, "brows": brows.astype(np.float32), "lids": lids}
    return per_model_cache(model, ("face_like_maps", resolution), make)


def face_like_albedo(model: MorphableModel, skin_rgb, rng: np.random.Generator,
                     resolution: int = 256) -> np.ndarray:
    """Linear albedo (R, R, 3) of UV tile 0: skin with a little mottling, darker brows,
    reddish lips and slightly darker eyelids."""
    maps = _feature_maps(model, resolution)
    skin = np.asarray(skin_rgb, np.float32)
    noise = rng.normal(0, 1, (resolution // 16, resolution // 16)).astype(np.float32)
    import cv2
    mottle = 1 + 0.05 * cv2.resize(noise, (resolution, resolution), interpolation=cv2.INTER_CUBIC)
    img = np.broadcast_to(skin, (resolution, resolution, 3)) * mottle[..., None]
    lip = skin * np.array([1.0, 0.55, 0.55], np.float32) * 0.8
    brow = np.array([0.05, 0.035, 0.025], np.float32) * rng.uniform(0.6, 1.5)
    img = img * (1 - 0.25 * maps["lids"][..., None])
    img = img * (1 - maps["lips"][..., None]) + lip * maps["lips"][..., None]
    img = img * (1 - maps["brows"][..., None]) + brow * maps["brows"][..., None]
    return np.clip(img, 0, 1).astype(np.float32)


def face_like_head(model: MorphableModel, seed: int, identity_scale: float = 1.0,
                   vertices: np.ndarray | None = None, name: str | None = None) -> SimHead:
    """A random identity (``identity_scale`` sigmas) with a face-like painted albedo."""
    rng = np.random.default_rng([seed, 7])
    if vertices is None:
        coeffs = identity_scale * rng.standard_normal(model.identity.shape[0])
        vertices = model.shape(coeffs)
    skin = SKIN_TONES[seed % len(SKIN_TONES)]
    albedo = face_like_albedo(model, skin, rng)
    colors = np.tile(np.asarray(skin, np.float32), (model.n_vertices, 1))
    for part, rgb in PART_COLORS.items():
        if part in model.vertex_sets:
            colors[model.vertex_sets[part]] = rgb
    iris_rgb = np.array(PART_COLORS["iris_left"], np.float32) * rng.uniform(0.7, 2.0)
    for side in ("left", "right"):
        # the eyeball's front cap: iris within ~28 degrees of the gaze axis, pupil within ~11
        ids = part_vertices(model, [f"eyeball_{side}"])
        v = np.asarray(vertices)[ids]
        centre = v.mean(axis=0)
        d = v - centre
        cos = d[:, 2] / np.maximum(np.linalg.norm(d, axis=1), 1e-12)
        colors[ids[cos > np.cos(np.radians(28))]] = iris_rgb
        colors[ids[cos > np.cos(np.radians(11))]] = (0.01, 0.01, 0.01)
    return head_from_model(model, vertices, albedo, PART_COLORS, skin, "population",
                           name or f"face-like test head {seed}", vertex_colors=colors)


def sim_head(model: MorphableModel, model_dir, seed: int, workdir) -> SimHead:
    """A population head (``hifihead synth heads`` subject ``seed`` at 256 px, when the synth
    package provides ``scene.head_from_subject``), else ``face_like_head``."""
    from pathlib import Path

    from ..synth import scene
    if hasattr(scene, "head_from_subject"):
        from ..synth import population
        out = Path(workdir) / f"population-{seed}"
        population.generate(Path(model_dir), out, n=1, seed=seed, resolution=256)
        return scene.head_from_subject(population.subject_dir(out, 0), model)
    return face_like_head(model, seed)


def stills_capture(src, indices: list[int], out, source_path: str = "simulated stills"):
    """A ``stills`` capture folder made of some frames of another capture (same cameras,
    same stored orientation), as a set of portrait photos would be."""
    from pathlib import Path

    from ..capture.folder import CaptureWriter
    out = Path(out)
    with CaptureWriter(out, source={"kind": "simulated", "path": source_path, "camera": "truedepth"},
                       mode="stills") as w:
        w.set_cameras(src.color_intrinsics(0), src.depth_intrinsics(0), rotation_to_upright=src.rotation_to_upright)
        for k, i in enumerate(indices):
            path = src.root / src.frames[i].color
            color = path.read_bytes() if path.suffix == ".jpg" else src.color(i)
            w.add_frame(color, src.depth(i), float(k), source=f"frame {i}")
        w.finish()
    return out


def blank_capture(out, n_frames: int = 12, mode: str = "video"):
    """A capture of a textured wall 0.6 m away: no face anywhere."""
    from pathlib import Path

    import cv2

    from ..capture.folder import CaptureWriter
    from ..synth.simulator import TRUEDEPTH_PORTRAIT
    K = TRUEDEPTH_PORTRAIT
    rng = np.random.default_rng(0)
    out = Path(out)
    with CaptureWriter(out, source={"kind": "simulated", "path": "blank wall", "camera": "truedepth"}, mode=mode) as w:
        w.set_cameras(K, K)
        for i in range(n_frames):
            low = rng.random((6, 5, 3)).astype(np.float32)
            img = (cv2.resize(low, (K.width, K.height), interpolation=cv2.INTER_CUBIC) * 120 + 60).clip(0, 255)
            w.add_frame(img.astype(np.uint8), np.full((K.height, K.width), 0.6, np.float32), i / 30)
        w.finish()
    return out
