"""The select-frames stage end to end: landmarks -> screening -> depth -> selection -> output.

See ``stages/select_frames.py`` for the output folder layout.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..capture.camera import rotate_image, stored_rows
from ..capture.folder import Capture
from ..errors import InputError
from ..model import package
from ..parallel import one_thread_per_library, process_pool
from ..progress import progress
from ..synth.trajectory import angles_from_rotation
from . import landmarks as L
from . import report
from .depth import box_reach, landmark_box, lift, preprocess, preprocess_near, register_to_color, registered_by_rotation
from .fusion import fuse_view
from .screening import FrameInfo, around_candidates, rough_poses, screen
from ..geometry import vertex_normals
from .selection import View, refine, rigidity, sharpness
from .settings import Settings


@dataclass
class Outcome:
    out: Path
    views: dict
    report: dict


# --- landmark detection (in worker processes) ---------------------------------------------------

_W: dict = {}


def _worker_init(root: str, rotation: int, detector: str, tracking: bool, landmarks_file: str | None,
                 selection) -> None:
    _W.update(cap=Capture(root), rotation=rotation, selection=selection, tracking=tracking,
              det=L.make_detector(detector, tracking, Path(landmarks_file) if landmarks_file else None))


def _detect_runs(runs: list[list[int]]) -> list[tuple[int, np.ndarray | None, float, tuple[int, int]]]:
    """Detect each run of frames in order; a tracking detector starts each run afresh unless it
    is the worker's first (the frames of a run follow each other, runs do not)."""
    cap, rot, det = _W["cap"], _W["rotation"], _W["det"]
    out = []
    for run in runs:
        if _W.get("used") and _W["tracking"]:
            det.reset()
        _W["used"] = True
        for i in run:
            img = rotate_image(cap.color(i), rot)
            lm = det.detect(img, i)
            sharp = float("nan")
            if lm is not None:
                sharp = sharpness(img, lm.bbox(), _W["selection"])
            out.append((i, None if lm is None else lm.points, sharp, img.shape[:2]))
    return out


def detect_all(cap: Capture, settings: Settings, landmarks_file: Path | None, video: bool,
               workers: int, more=None) -> tuple[list, str, dict]:
    """Landmarks (upright pixels or None) and sharpness per detected frame; the scheme name and
    detector info. Video frames are split into contiguous chunks, one per worker, so that a
    tracking detector sees them in order. With ``settings.landmark_stride`` s > 1 (video,
    MediaPipe, captures long enough to gain) a coarse pass over every s-th frame plans, and
    only the frames ``more(coarse results)`` names (``screening.around_candidates``) are
    detected, run by run; the other frames have no entry."""
    kind = "file" if landmarks_file is not None else settings.detector
    tracking = settings.tracking and video
    n = len(cap)
    workers = max(1, min(workers, n // 8 or 1))
    args = (str(cap.root), cap.rotation_to_upright, kind, tracking,
            str(landmarks_file) if landmarks_file else None, settings.selection)
    if kind == "file":
        scheme = L.FileLandmarks(landmarks_file).scheme
        info = {"name": "file", "path": str(landmarks_file), "scheme": scheme}
    else:
        scheme = L.MEDIAPIPE
        info = {"name": "mediapipe-facemesh", "refine_landmarks": True, "tracking": tracking,
                "version": _mediapipe_version()}
    info["workers"] = workers
    # MediaPipe always runs in worker processes: the parent never starts its threads, so
    # forking workers (fast: nothing to re-import) stays safe however often the stage runs
    if kind == "file":
        _worker_init(*args)
        try:
            res = []
            for i in progress(range(n), desc="landmarks", total=n):
                res.extend(_detect_runs([[i]]))
        finally:
            _W["det"].close()
            _W.clear()
        return res, scheme, info
    stride = settings.landmark_stride if video and more is not None else 1
    if stride > 1 and len(range(0, n, stride)) + len(settings.groups) * (
            settings.screening.keep_per_group + 2 * stride) >= n:
        stride = 1          # a short capture: the two passes would detect about every frame anyway
    with process_pool(workers, _worker_init, args) as pool:
        def detect(runs: list[list[int]]) -> list:
            return [r for chunk in pool.map(_detect_runs, _chunks(runs, workers, video)) for r in chunk]
        if stride == 1:
            res = detect([list(range(n))])
        else:
            # the coarse pass only plans (its tracker jumps stride frames: rougher landmarks)
            dense = more(detect([list(range(0, n, stride))]))
            res = detect(_runs(dense or list(range(n))))    # no usable coarse frame: every frame
            info.update(stride=stride, frames_detected=len(res))
    return sorted(res, key=lambda r: r[0]), scheme, info


def _runs(indices: list[int]) -> list[list[int]]:
    """Sorted frame indices as runs of consecutive frames."""
    runs: list[list[int]] = []
    for i in indices:
        if runs and i == runs[-1][-1] + 1:
            runs[-1].append(i)
        else:
            runs.append([i])
    return runs


def _chunks(runs: list[list[int]], workers: int, video: bool) -> list[list[list[int]]]:
    """The runs per worker. Video: the frames in order, cut into ``workers`` contiguous pieces
    of about equal size (a tracking detector sees its frames in order; a cut splits a run);
    stills: interleaved, one frame per run (even work)."""
    flat = [(k, i) for k, run in enumerate(runs) for i in run]
    if not video:
        return [[[i] for _, i in flat[w::workers]] for w in range(workers)]
    bounds = np.linspace(0, len(flat), workers + 1).round().astype(int)
    out = []
    for w in range(workers):
        piece: list[list[int]] = []
        last = None
        for k, i in flat[bounds[w]:bounds[w + 1]]:
            if k != last:
                piece.append([])
                last = k
            piece[-1].append(i)
        out.append(piece)
    return out


def _mediapipe_version() -> str:
    try:
        from importlib.metadata import version
        return version("mediapipe")
    except Exception:  # noqa: BLE001 - informational only
        return "unknown"


# --- the stage ------------------------------------------------------------------------------------

def run(capture_dir: Path, out: Path, model_dir: Path, settings: Settings | None = None,
        landmarks_file: Path | None = None, workers: int | None = None) -> Outcome:
    """Run frame selection on a capture folder and write the views folder ``out`` atomically.
    Raises InputError (nothing written) when no face or no usable front frame exists."""
    with one_thread_per_library():      # frames are spread over our own workers and threads
        return _run(capture_dir, out, model_dir, settings or Settings(), landmarks_file, workers)


def _run(capture_dir: Path, out: Path, model_dir: Path, settings: Settings, landmarks_file: Path | None,
         workers: int | None) -> Outcome:
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    cap = Capture(capture_dir)
    model = package.load(model_dir)
    video = cap.manifest["mode"] == "video"
    rot = cap.rotation_to_upright
    n = len(cap)

    # 1. landmarks
    t = time.perf_counter()
    color_K = {i: cap.color_intrinsics(i).rotated(rot) for i in range(n)}

    def screened(det: list, scheme_name: str) -> list[FrameInfo]:
        frames = _frame_infos(det, n, scheme_name, color_K, cap)
        rough_poses(frames, L.scheme_for(scheme_name, model), color_K)
        screen(frames, settings, video)
        return frames

    def more(coarse: list) -> list[int]:     # the coarse pass -> the frames around the candidates
        return around_candidates(screened(coarse, L.MEDIAPIPE), settings, settings.landmark_stride, n)

    det, scheme_name, det_info = detect_all(cap, settings, landmarks_file, video,
                                            workers if workers is not None else settings.workers, more)
    scheme = L.scheme_for(scheme_name, model)
    timings["landmarks"] = time.perf_counter() - t

    # 2. screening
    t = time.perf_counter()
    frames = screened(det, scheme_name)
    timings["screening"] = time.perf_counter() - t
    n_faces = sum(f.landmarks is not None for f in frames)
    if n_faces == 0:
        raise InputError(cap.root, f"no face found: the landmark detector ({det_info['name']}) found no face "
                                   f"in any of the {n} frames; no views written")

    # 3. depth for the kept frames
    t = time.perf_counter()
    views: dict[int, View] = {}
    registration = cap.manifest["depth"]["registration"]
    d2c = registration.get("depth_to_color")
    d2c = None if d2c is None else np.asarray(d2c).reshape(4, 4)

    def frame_depth(i: int, depth_settings=settings.depth):
        d, dK = register_to_color(cap.depth(i), cap.depth_intrinsics(i), cap.color_intrinsics(i), rot, d2c)
        return preprocess(d, depth_settings), dK

    def lifted(f: FrameInfo):
        # a candidate needs only its landmarks' depth (the rows that hold them, when the
        # registration is a rotation); the whole map only once it is chosen
        i = f.index
        dK, cK = cap.depth_intrinsics(i), cap.color_intrinsics(i)
        rows = None
        if registered_by_rotation(dK, cK, rot, d2c):
            up = dK.rotated(rot)
            region = box_reach(landmark_box(f.landmarks.points, (up.height, up.width), up, color_K[i]),
                               (up.height, up.width), settings.depth)
            rows = stored_rows(region, rot, (dK.height, dK.width))
        d, dK_up = register_to_color(cap.depth(i, rows), dK, cK, rot, d2c)
        return f, dK_up, preprocess_near(f.landmarks.points, d, settings.depth, dK_up, color_K[i])

    kept = [f for f in frames if f.kept]
    # threads: the EXR decode and OpenCV's filters release the GIL (each frame on its own,
    # the same result in any order)
    with ThreadPoolExecutor(max(1, min(2, workers or settings.workers))) as pool:
        for f, dK, d in progress(pool.map(lifted, kept), desc="depth", total=len(kept)):
            views[f.index] = View(f, color_K[f.index], None, dK, lift(f.landmarks.points, d, dK, color_K[f.index]))
    timings["depth"] = time.perf_counter() - t

    # 4. selection
    t = time.perf_counter()
    # fusion.bilateral false: fused views average unfiltered frames, the temporal mean lowering
    # the noise without the filter's blur (docs/select-frames.md: tuning heads -5 %, test set -1 %)
    unfiltered = replace(settings.depth, bilateral_diameter=0)
    with ThreadPoolExecutor(max(1, min(2, workers or settings.workers))) as pool:
        fuse = _Fuser(views, scheme, settings, len(cap) if video else 0, lambda i: frame_depth(i)[0],
                      None if settings.fusion.bilateral else lambda i: frame_depth(i, unfiltered)[0], pool.map)
        chosen, groups = _select(frames, views, scheme, model, settings, video, cap, n_faces,
                                 lambda i: frame_depth(i)[0], fuse)
    # the fusions' seconds are summed over views that run two at a time: the rest of the step's
    # wall is at least 0
    timings["selection"] = max(0.0, time.perf_counter() - t - fuse.seconds)
    timings["fusion"] = fuse.seconds

    # 5. output
    t = time.perf_counter()
    timings["total_before_output"] = time.perf_counter() - t_start
    views_json, report_json = report.write(out, cap, model_dir, model, scheme, settings, frames, chosen, groups,
                                           det_info, timings, t_start)
    return Outcome(out, views_json, report_json)


def _frame_infos(det: list, n: int, scheme_name: str, color_K: dict, cap: Capture) -> list[FrameInfo]:
    """A FrameInfo per capture frame from the detections (index, points or None, sharpness,
    image shape); a frame without a detection was not run (``detected`` False)."""
    by_index = {r[0]: r for r in det}
    frames = []
    for i in range(n):
        if i not in by_index:
            frames.append(FrameInfo(i, detected=False))
            continue
        _, pts, sharp, shape = by_index[i]
        if (shape[1], shape[0]) != (color_K[i].width, color_K[i].height):
            raise InputError(cap.root / cap.frames[i].color, f"image is {shape[1]}x{shape[0]}, intrinsics say "
                                                            f"{color_K[i].width}x{color_K[i].height}")
        frames.append(FrameInfo(i, None if pts is None else L.Landmarks(scheme_name, pts), sharpness=sharp))
    return frames


class _Fuser:
    """Temporal depth fusion of a chosen view (``fusion.fuse_view``) with its landmarks lifted
    again from the fused depth; a no-op for stills or with ``fusion.frames`` 0. Neighbours'
    depth comes from the kept frames' (never a fused one) or is loaded; with ``load_unfiltered``
    (frame index -> depth without the bilateral filter) the view and its neighbours are fused
    unfiltered, and a view no neighbour joined keeps its filtered depth."""

    def __init__(self, views: dict[int, View], scheme: L.Scheme, settings: Settings, n_frames: int, load,
                 load_unfiltered=None, map_fn=map):
        self.views, self.scheme, self.s, self.n_frames, self.load = views, scheme, settings.fusion, n_frames, load
        self.load_unfiltered, self.map_fn = load_unfiltered, map_fn
        self.original: dict[int, np.ndarray] = {}
        self.seconds = 0.0
        self._lock = threading.Lock()

    def depth(self, i: int) -> np.ndarray:
        if self.load_unfiltered is not None:
            return self.load_unfiltered(i)
        if i in self.original:
            return self.original[i]
        v = self.views.get(i)
        return v.depth if v is not None and v.depth is not None else self.load(i)

    def __call__(self, v: View) -> None:
        if self.n_frames == 0 or self.s.frames <= 0 or v.fusion is not None:
            return
        t = time.perf_counter()
        self.original[v.frame.index] = filtered = v.depth
        if self.load_unfiltered is not None:
            v.depth = self.load_unfiltered(v.frame.index)
        v.fusion = fuse_view(v, self.scheme, self.n_frames, self.depth, self.s, self.map_fn)
        v.fusion["bilateral"] = self.load_unfiltered is None
        if self.load_unfiltered is not None and v.fusion["frames_used"] <= 1:
            v.depth = filtered              # alone: the filter's noise reduction is all there is
        v.points3d = lift(v.frame.landmarks.points, v.depth, v.depth_K, v.color_K)
        with self._lock:        # two groups' views are fused at once (``_select``)
            self.seconds += time.perf_counter() - t


def _select(frames: list[FrameInfo], views: dict[int, View], scheme: L.Scheme, model, settings: Settings,
            video: bool, cap: Capture, n_faces: int, load_depth,
            fuse=lambda v: None) -> tuple[dict[str, View], dict[str, dict]]:
    """The chosen view per group, and per group its counts (and why it is missing). A chosen
    view gets its whole preprocessed depth map from ``load_depth`` (frame index -> (H, W))."""
    s = settings.selection
    normals = vertex_normals(model.mean, model.triangles)[np.maximum(scheme.vertex, 0)]
    groups: dict[str, dict] = {}
    cands_of = {g.name: [views[f.index] for f in frames if f.group == g.name and f.kept] for g in settings.groups}
    all_jaw = [_jaw(v, scheme) for c in cands_of.values() for v in c]
    all_jaw = [j for j in all_jaw if np.isfinite(j)]
    for g in settings.groups:
        cands = cands_of[g.name]
        groups[g.name] = {"candidates": len(cands), "in_window": sum(f.group == g.name for f in frames)}
        if video and len(cands) >= 5:
            # motion blur: relative to the group's own frames
            med = float(np.median([v.frame.sharpness for v in cands]))
            for v in cands:
                if v.frame.sharpness < s.blur_relative_min * med:
                    v.frame.reasons.append("blurred")
        if video:
            # an open jaw lowers the chin: its 3D distance to the nose bridge grows
            jaw = {v.frame.index: _jaw(v, scheme) for v in cands}
            ok = [j for j in jaw.values() if np.isfinite(j)]
            ref = np.median(ok) if len(ok) >= 5 else np.median(all_jaw) if len(all_jaw) >= 5 else np.nan
            for v in cands:
                if np.isfinite(jaw[v.frame.index]):
                    v.frame.extra["chin_to_bridge_mm"] = round(jaw[v.frame.index] * 1e3, 2)
                if np.isfinite(ref) and jaw[v.frame.index] > s.jaw_relative_max * ref and "mouth_open" not in v.frame.reasons:
                    v.frame.reasons.append("mouth_open")
        for v in cands:
            lifted = int((scheme.rigid & np.isfinite(v.points3d).all(axis=1)).sum())
            v.frame.extra["rigid_landmarks_3d"] = lifted
            if lifted < s.min_landmarks_3d:
                v.frame.reasons.append("no_depth")
    chosen: dict[str, View] = {}
    front_cands = sorted((v for v in cands_of["front"] if not v.frame.reasons), key=lambda v: -v.frame.sharpness)
    if not front_cands:
        raise InputError(cap.root, "no usable front frame: " + report.failure_summary(
            frames, n_faces, groups["front"]["in_window"]) + "; no views written")
    front_group = settings.group("front")
    front = _sharpest(front_cands, lambda v: front_group.distance(v.frame.pose.yaw, v.frame.pose.pitch),
                      s.sharpness_tolerance)
    chosen["front"] = front
    front.frame.extra["selected"] = True
    front.depth = load_depth(front.frame.index)
    fuse(front)      # before the other groups' rigidity and ICP against it

    def pick(g) -> View | None:
        """The group's view: its candidates' rigidity against the front, the choice, its fusion
        and ICP. Touches only the group's own candidates (and reads the front)."""
        cands = sorted((v for v in cands_of[g.name] if not v.frame.reasons), key=lambda v: -v.frame.sharpness)
        fits = []
        for v in cands:
            fit, used = rigidity(front, v, scheme, normals, s)
            v.fit, v.used = fit, used
            if fit is None:
                v.frame.reasons.append("too_few_common_landmarks")
                v.frame.extra["rigidity"] = {"used": int(used.sum())}
                continue
            # the view's pose via the front: rough front pose + the (accurate) rigid motion
            yaw, pitch, roll = angles_from_rotation(fit.R @ front.frame.pose.R)
            v.frame.extra["rigidity"] = {"used": int(used.sum()), "inliers": fit.n_inliers,
                                         "fraction": round(fit.inlier_fraction, 4), "rms_mm": round(fit.rms_m * 1e3, 3),
                                         "yaw_deg": round(yaw, 2), "pitch_deg": round(pitch, 2)}
            margin = s.refined_window_margin_deg if video else 0.0
            if not g.contains(yaw, pitch, margin):
                v.frame.reasons.append("outside_window")
                continue
            fits.append(fit.inlier_fraction)
        # an expression change shows as a dip in the share of inliers among frames of similar pose
        floor = s.min_inlier_fraction
        if video and len(fits) >= 5:
            floor = max(floor, float(np.median(fits)) - s.max_inlier_drop)
        survivors = []
        for v in cands:
            if v.fit is None or v.frame.reasons:
                continue
            if v.fit.n_inliers < s.min_inliers or v.fit.inlier_fraction < floor:
                v.frame.reasons.append("non_rigid")
            else:
                survivors.append(v)
        best = _sharpest(survivors, lambda v: g.distance(v.frame.extra["rigidity"]["yaw_deg"],
                                                         v.frame.extra["rigidity"]["pitch_deg"]), s.sharpness_tolerance)
        if best is None:
            return None
        best.frame.extra["selected"] = True
        best.depth = load_depth(best.frame.index)
        fuse(best)
        if s.icp:
            best.icp["report"] = refine(front, best, scheme, s)
        return best

    # the other groups are independent of each other once the front is fused: two at a time
    # (their fusion's depth decode, k-d trees and filters release the GIL)
    others = [g for g in settings.groups if g.name != "front"]
    with ThreadPoolExecutor(max(1, min(2, len(others)))) as pool:
        picked = list(pool.map(pick, others))
    for g, best in zip(others, picked):
        if best is None:
            groups[g.name]["missing"] = ("no frame in its pose window" if groups[g.name]["in_window"] == 0 else
                                         "no candidate passed screening, blur and rigidity checks")
        else:
            chosen[g.name] = best
    return chosen, groups


def _sharpest(cands: list[View], centre_distance, tolerance: float) -> View | None:
    """The sharpest candidate; among those within ``tolerance`` (relative) of the sharpest,
    the one nearest the group's centre pose (blur scores that close are the same sharpness)."""
    if not cands:
        return None
    top = max(v.frame.sharpness for v in cands)
    close = [v for v in cands if v.frame.sharpness >= (1 - tolerance) * top]
    return min(close, key=centre_distance)


def _jaw(v: View, scheme: L.Scheme) -> float:
    """3D distance (m) from the chin to the nose bridge, NaN without depth at either."""
    if scheme.chin < 0 or scheme.bridge < 0:
        return float("nan")
    return float(np.linalg.norm(v.points3d[scheme.chin] - v.points3d[scheme.bridge]))
