"""optimize's geometry without torch, and a second process to run it in.

In the geometry-first schedule (``optimize.optimise_geometry_first``) the shape and the poses
come from the depth alone: the Gauss-Newton refinement (``depth_refine``) from fit-init's start,
and at the end the per-vertex refinement (``vertex_refine``) on the poses and identity it
left; neither needs torch. So ``GeometryWorker`` runs them in a second process while the stage
imports torch (~2 s), sets up the renderer and fits albedo and light: the same computation on
the same inputs (the stage's own, sent to it), the wall time of the longer branch instead of
the sum. The worker is started first of all: it imports Open3D (~0.5 s, the closest points of
both refinements) while the stage reads the inputs (``prepare``), and the stage imports torch
after sending them. This module imports neither torch nor Open3D, so the stage process pays
neither import for the geometry.

Protocol (one pipe): stage -> ("inputs", inputs less the basis, depth qualities, views folder); worker ->
("geometry", start, result, notes, seconds); stage -> ("poses", poses, identity) with the
values the stage holds after setting the refinement's result (float32 parameters), or
("stop",); worker -> ("vertex", result, seconds). A failure in the worker is ("error", ...),
raised again in the stage as the same kind of error.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import multiprocessing
import sys
import time
import traceback
from functools import partial
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry import vertex_normals
from ..model import package
from . import crops as C
from . import quality as Q
from .optimize_inputs import _fit_vector, load_inputs, multiview_settings, single_view_settings
from .settings import Settings


@dataclasses.dataclass
class Inputs:
    """What both processes read: the views' documents and crops, the settings they imply,
    the shape basis, its number of modes used and fit-init's identity (K,)."""

    vdoc: dict
    idoc: dict
    views: list[C.ViewCrop]
    notes: list[str]
    settings: Settings
    model: package.MorphableModel
    n_components: int
    identity0: np.ndarray


def read_inputs(views_dir: Path, init_dir: Path, model_dir: Path, s: Settings) -> Inputs:
    """The views at fit-init's poses, the single-view and smile settings, and the basis."""
    vdoc, idoc, views, notes = load_inputs(Path(views_dir), Path(init_dir), s)
    s, single_notes = single_view_settings(s, len(views))
    model = package.load(model_dir)
    s, multi_notes = multiview_settings(s, views, model, np.asarray(idoc["shape"]["identity"] or [], np.float64))
    basis = idoc["shape"].get("basis")
    if basis and basis != model.manifest.get("name"):
        raise InputError(Path(init_dir) / "fit-init.json",
                         f"its identity coefficients are for the basis {basis!r}, not {model.manifest.get('name')!r} "
                         f"({model_dir}): run fit-init with the same --model")
    K = model.identity.shape[0] if s.shape_components is None else min(s.shape_components, model.identity.shape[0])
    return Inputs(vdoc, idoc, views, notes + single_notes + multi_notes, s, model, K,
                  _fit_vector(idoc["shape"]["identity"], K))


def prepare(views_dir: Path, init_dir: Path, model_dir: Path, s: Settings) -> tuple[Inputs, list[Q.DepthQuality]]:
    """``read_inputs`` and the views' ``depth_qualities``: what both processes work from."""
    with blas_context(s):
        inputs = read_inputs(views_dir, init_dir, model_dir, s)
        return inputs, depth_qualities(inputs.views)


def blas_context(s: Settings):
    """Context: numpy's BLAS on one thread when ``s.threads`` is 1 (the depth refinement's
    products), else unchanged; both processes of a run compute in it."""
    if s.threads == 1:
        from ..parallel import one_blas_thread
        return one_blas_thread()
    return contextlib.nullcontext()


def depth_qualities(views: list[C.ViewCrop]) -> list[Q.DepthQuality]:
    """Each view's depth noise and quantisation over its face crop, facial hair left out."""
    return [Q.depth_quality(v.depth, v.face_mask & (True if v.hair_zone is None else ~v.hair_zone),
                            float(v.intrinsics[0])) for v in views]


def make_refine(model: package.MorphableModel, views_dir: Path, vdoc: dict, views: list[C.ViewCrop], s: Settings,
                dq: list[Q.DepthQuality], notes: list[str]):
    """The depth refinement as ``refine(identity (K,), poses (B, 4, 4), expressions (B, E),
    views_move=None) -> (identity, poses, info or None, shared expression or None)``, or None
    when it is off (or cannot run: one view with expressions). Its notes go to ``notes``."""
    if not (s.refine.iterations > 0 and s.weights.depth > 0):
        return None
    if s.expressions and len(views) == 1:
        notes.append("depth refinement skipped: a single view with expressions on (its prior comes from single_view)")
        return None
    used = {v["group"]: v for v in vdoc["views"]}
    entries = [used[v.group] for v in views]
    front_i = next((i for i, v in enumerate(views) if v.group == "front"), 0)

    # MAP: the prior's weight sigma^2 grows with the front view's estimated depth noise
    # and with the samples one quantisation terrace holds (the refinement samples the depth at
    # about max(voxel, depth pixel) spacing; an effective sample count, as the Adam term's)
    fq = dq[front_i]
    q = fq.sigma_mm
    rs = copy.deepcopy(s.refine)
    rs.sigma_mm *= max(1.0, q / s.depth_noise_reference_mm) if math.isfinite(q) else 1.0
    ve = used[views[front_i].group]
    Kd = ve.get("depth_intrinsics") or ve["color_intrinsics"]
    spacing = max(s.refine.voxel_mm, float(np.median(views[front_i].depth[views[front_i].depth > 0])) * 1e3 / Kd["fx"]
                  if (views[front_i].depth > 0).any() else 0.0)
    rs.sigma_mm *= math.sqrt(max(1.0, fq.terrace_mm / spacing))
    expr_basis = None
    if s.expressions:
        expr_basis = model.expressions[[model.expression_names.index(e) for e in s.expressions]]
    hair = any(v.hair_zone is not None for v in views)

    def refine_once(c, T, e, views_move=None, coarse=True):
        from . import depth_refine       # Open3D's closest points: imported where they run

        exclude = bound = None
        if hair:
            X = model.shape(c)
            near_hair = partial(depth_refine.hair_vertices, X, vertex_normals(X, np.asarray(model.triangles)), T,
                                np.stack([v.intrinsics for v in views]), [v.hair_zone for v in views])
            exclude = near_hair(rs.hair_margin_mm * 1e-3)
            if rs.hair_bound_mm > 0:
                bound = near_hair(rs.hair_bound_mm * 1e-3)
        call = dataclasses.replace(rs, views_move=rs.views_move if views_move is None else views_move,
                                   coarse_iterations=rs.coarse_iterations if coarse else 0)
        try:
            r = depth_refine.refine(model, Path(views_dir), entries, T, front_i, c, call,
                                    drop=[v.hair_mask_depth for v in views], exclude=exclude,
                                    noise_mm=q if exclude is not None else None,   # outliers: hair
                                    outer_bound=bound,
                                    expressions=None if expr_basis is None else (expr_basis, e.mean(0)),
                                    steps_mm=[d.step_mm for d in dq])
        except InputError as err:       # e.g. depth almost all holes: keep the start
            notes.append(f"depth refinement skipped: {err}")
            return c, T, None, None
        return r.identity, r.poses, r.info, r.expression

    def refine(c, T, e, views_move=None):
        # with facial hair, refine.hair_rounds in a row: the hair's model vertices come from
        # projecting the model at its pose, which fit-init can leave far off (9 mm)
        rounds = rs.hair_rounds if hair else 1
        out = (c, T, None, None)
        for i in range(rounds):
            if out[3] is not None:
                e = np.broadcast_to(out[3], e.shape)
            r = refine_once(out[0], out[1], e, views_move, coarse=i == 0)   # later rounds start at a fit
            if r[2] is None:        # this round could not run: keep the last that did
                break
            out = r
            out[2]["rounds"] = i + 1
        return out
    return refine


def geometry_first(s: Settings, views: list[C.ViewCrop], refine, notes: list[str]) -> bool:
    """Whether the geometry-first schedule runs (else the joint Adam loop; its note says why)."""
    if not (s.geometry_first.enabled and refine is not None):
        return False
    if any(v.hair_mask is not None and v.hair_mask.any() for v in views) and not s.geometry_first.facial_hair:
        notes.append("geometry first: facial hair found, the joint Adam schedule instead")
        return False
    return True


def geometry_start(inputs: Inputs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The refinement's start: fit-init's identity (K,), the views' poses (B, 4, 4) and zero
    expressions (B, E)."""
    s = inputs.settings
    return (inputs.identity0.copy(), np.stack([v.pose for v in inputs.views]).astype(np.float64),
            np.zeros((len(inputs.views), len(s.expressions))))


def vertex_refinement(inputs: Inputs, views_dir: Path, poses: np.ndarray, identity: np.ndarray,
                      dq: list[Q.DepthQuality], refine_info: dict | None):
    """``vertex_refine.after_optimize`` on the inputs: (offset or None, diagnostics or None, notes)."""
    from . import vertex_refine

    return vertex_refine.after_optimize(inputs.model, Path(views_dir), inputs.vdoc, inputs.views, poses, identity,
                                        dq, inputs.settings, refine_info)


# --- the second process ---------------------------------------------------------------------

def worth_starting(s: Settings) -> bool:
    """Whether the settings can lead to the geometry-first schedule (the worker checks the rest)."""
    return s.geometry_first.enabled and s.geometry_first.worker and s.refine.iterations > 0 and s.weights.depth > 0


def _context():
    # fork where it is safe and cheap (Linux: nothing but numpy is loaded yet); else spawn
    methods = multiprocessing.get_all_start_methods()
    return multiprocessing.get_context("fork" if "fork" in methods and sys.platform.startswith("linux") else "spawn")


def _work(conn, stage_end, model_dir: Path, s: Settings) -> None:
    stage_end.close()          # this process's copy of the stage's end: EOF when the stage closes it
    try:
        t0 = time.perf_counter()
        # Open3D's import, while the stage reads; the vertex refinement's (scipy.sparse.linalg)
        # waits for the Gauss-Newton's result, beside the stage's appearance fit
        from . import depth_refine  # noqa: F401
        t1 = time.perf_counter()
        msg = conn.recv()
        if msg[0] != "inputs":
            return
        inputs = Inputs(**msg[1], model=package.load(model_dir))
        waited = {"worker_imports_s": t1 - t0, "worker_inputs_wait_s": time.perf_counter() - t1}
        with blas_context(s):
            _geometry(conn, inputs, msg[2], msg[3], waited)
    except EOFError:               # the stage closed the pipe first (its inputs failed): nothing to do
        pass
    except InputError as e:         # picklable: the stage raises this very error
        conn.send(("error", "input", e))
    except BaseException:      # noqa: BLE001 - everything goes back to the stage, which raises it
        conn.send(("error", "fault", traceback.format_exc()))
    finally:
        conn.close()


def _geometry(conn, inputs: Inputs, dq: list[Q.DepthQuality], views_dir: Path, waited: dict[str, float]) -> None:
    notes: list[str] = []
    refine = make_refine(inputs.model, views_dir, inputs.vdoc, inputs.views, inputs.settings, dq, notes)
    if not geometry_first(inputs.settings, inputs.views, refine, []):
        conn.send(("geometry", None, None, notes, waited))
        return
    t1 = time.perf_counter()
    start = geometry_start(inputs)
    result = refine(*start, views_move=True)
    t2 = time.perf_counter()
    conn.send(("geometry", start, result, notes, {**waited, "worker_refine_s": t2 - t1}))
    if result[2] is None:
        return
    msg = conn.recv()
    if msg[0] != "poses":
        return
    t3 = time.perf_counter()
    vertex = vertex_refinement(inputs, views_dir, msg[1], msg[2], dq, result[2])
    conn.send(("vertex", vertex, {"worker_poses_wait_s": t3 - t2, "worker_vertex_refine_s": time.perf_counter() - t3}))


class GeometryWorker:
    """The geometry of one optimize run in a second process (module docstring)."""

    def __init__(self, model_dir: Path, s: Settings):
        ctx = _context()
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_work, args=(child, self._conn, Path(model_dir), s),
                                 daemon=True, name="hifihead-optimize-geometry")
        self._proc.start()
        child.close()
        self._started = self._waiting_for_poses = self._vertex_pending = False
        self.timings: dict[str, float] = {}       # the worker's own seconds per phase

    def start(self, views_dir: Path, inputs: Inputs, dq: list[Q.DepthQuality]) -> None:
        """The inputs (``prepare``'s, of the views in ``views_dir``): the geometry starts. Once."""
        if self._started:
            return
        fields = {f.name: getattr(inputs, f.name) for f in dataclasses.fields(inputs) if f.name != "model"}
        # the geometry reads the views' depth, masks and landmarks: their colour (3/4 of the
        # 11 MB the pipe would carry) stays here
        fields["views"] = [dataclasses.replace(v, rgb=None, srgb=None) for v in inputs.views]
        self._conn.send(("inputs", fields, dq, Path(views_dir)))   # the basis the worker loads itself
        self._started = True

    def _recv(self, kind: str):
        try:
            msg = self._conn.recv()
        except EOFError:
            self._proc.join(5)
            raise RuntimeError(f"optimize's geometry process ended without a result "
                               f"(exit code {self._proc.exitcode})") from None
        if msg[0] == "error":
            self.close()
            if msg[1] == "input":
                raise msg[2] from None
            raise RuntimeError(f"optimize's geometry process failed:\n{msg[2]}")
        if msg[0] != kind:
            raise RuntimeError(f"optimize's geometry process sent {msg[0]!r}, expected {kind!r}")
        return msg

    def geometry(self, start: tuple[np.ndarray, np.ndarray, np.ndarray], notes: list[str]):
        """The refinement's result from ``start`` (identity, poses, expressions), as ``make_refine``'s
        function returns it; its notes are appended to ``notes``. None when the worker found the
        geometry-first schedule not to apply."""
        _, got_start, result, worker_notes, timings = self._recv("geometry")
        notes.extend(worker_notes)
        self.timings.update(timings)
        if result is None:
            return None
        if not all(np.array_equal(a, b) for a, b in zip(start, got_start)):
            self.close()
            raise RuntimeError("optimize's geometry process started from other values than the stage")
        self._waiting_for_poses = result[2] is not None
        return result

    def fixed(self, poses: np.ndarray, identity: np.ndarray) -> None:
        """The poses (B, 4, 4) and identity (K,) the stage holds: the vertex refinement starts."""
        if self._waiting_for_poses:
            self._conn.send(("poses", poses, identity))
            self._waiting_for_poses = False
            self._vertex_pending = True

    def vertex_refinement(self):
        """The vertex refinement's (offset or None, diagnostics or None, notes); None when it
        was not started (``fixed`` not called)."""
        if not self._vertex_pending:
            return None
        self._vertex_pending = False
        _, result, timings = self._recv("vertex")
        self.timings.update(timings)
        return result

    def close(self) -> None:
        """Stop the worker (if it still runs) and wait for it."""
        if self._waiting_for_poses:
            try:
                self._conn.send(("stop",))
            except (BrokenPipeError, OSError):
                pass
            self._waiting_for_poses = False
        self._conn.close()
        self._proc.join(10)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join()
