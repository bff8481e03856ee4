"""Start-up: each stage imports only the heavy libraries its work needs (each costs seconds
of CPU per process: open3d ~2.2 s, torch ~1.2 s, mediapipe ~0.7 s, measured by
``scripts/bench_pipeline.py --imports``). Checked in fresh interpreters, since this test
session has imported everything already."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO

TOOLS = Path(__file__).resolve().parents[1] / "tools"
HEAVY = ("torch", "open3d", "mediapipe", "numba", "scipy", "sklearn", "pandas", "matplotlib", "dash", "jsonschema",
         "scipy.spatial", "scipy.ndimage")         # ~0.1-0.2 s each beside scipy.sparse
IMAGE_IO = ("cv2", "OpenImageIO", "OpenEXR")      # ~0.15 s together: only where images are read or written
STAGES = ("ingest", "select_frames", "fit_init", "optimize", "regional_fit", "refine_maps", "complete_head",
          "rig", "hair", "head_textures", "export")


def _loaded_after(code: str) -> list[str]:
    """The HEAVY and IMAGE_IO libraries in sys.modules after running ``code`` in a fresh interpreter."""
    probe = f"import sys, json\n{code}\nprint(json.dumps([h for h in {HEAVY + IMAGE_IO!r} if h in sys.modules]))"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TOOLS), os.environ.get("PYTHONPATH", "")]))
    p = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_stage_modules_import_no_heavy_library():
    # the stage modules are click wrappers: --help and argument errors cost no heavy import
    loaded = _loaded_after("\n".join(f"import hifihead.stages.{s}" for s in STAGES))
    assert loaded == []                         # ingest's --format choices are names, its readers load on use


@pytest.mark.parametrize("module, absent", [
    ("hifihead.frames.pipeline", ("open3d", "torch")),       # select-frames: umeyama, not the ICP surface
    ("hifihead.texture.pipeline", ("open3d", "torch")),
    ("hifihead.head.pipeline", ("open3d", "torch")),
    ("hifihead.head.texturing", ("open3d", "torch", "scipy")),   # head-textures: numpy (its seam solve too)
    ("hifihead.fitting.optimize", ("numba", "open3d")),      # its visibility is render.zbuffer's
    ("hifihead.fitting.geometry_worker", ("torch", "open3d")),   # forked before torch's import
    ("hifihead.refine.infer", ("open3d", "torch")),          # CPU inference: refine/forward.py
    ("hifihead.refine.package", ("torch",)),                 # the weights are npz arrays
    ("hifihead.devices", ("torch",)),
    ("hifihead.export.write", ("cv2", "OpenImageIO", "OpenEXR", "scipy")),   # JSON, PLY and bytes
    ("hifihead.capture.record3d", ("cv2",)),                 # an .r3d's JPEGs are copied, not decoded
])
def test_stage_libraries_skip_what_they_do_not_use(module, absent):
    loaded = _loaded_after(f"import {module}")
    assert not set(absent) & set(loaded), loaded


def test_rig_stage_runs_without_open3d(request, tmp_path):
    # the rig's measures (lid and lip gaps, penetration, crossing edges) are numpy
    # (hifihead.geometry, render.zbuffer): importing Open3D was a fifth of the stage
    built = REPO / "models" / "ict"
    model_dir = built if (built / "model.json").is_file() else request.getfixturevalue("ict_model_dir")
    head, out = tmp_path / "head", tmp_path / "rig"
    code = (f"from pathlib import Path\nfrom hifihead import artefacts\nfrom hifihead.model import package\n"
            f"from hifihead.rig.pipeline import run\nm = package.load(Path({str(model_dir)!r}))\n"
            f"head = Path({str(head)!r})\nhead.mkdir()\nartefacts.write_ply(head / 'head.ply', m.mean, m.triangles)\n"
            f"(head / 'head.json').write_text('{{\"format\": \"hifihead.head/2\", \"reference\": {{}}}}')\n"
            f"doc = run(head, Path({str(out)!r}), Path({str(model_dir)!r}))\n"
            f"assert doc['metrics']['self_intersections']['neutral']")
    loaded = _loaded_after(code)
    assert "open3d" not in loaded and (out / "rig.json").is_file(), loaded
    # its documents (head.json read, rig.json written) pass the compiled schema checks:
    # jsonschema (~0.1 s) is imported only to word a violation
    assert "jsonschema" not in loaded, loaded


def test_select_frames_icp_needs_no_scipy():
    # its k-d tree is OpenCV's (hifihead.geometry.NearestPoints): scipy.spatial cost ~0.45 s
    code = ("import numpy as np\nfrom hifihead.frames import rigid\n"
            "g = np.stack(np.meshgrid(np.linspace(-0.05, 0.05, 30), np.linspace(-0.05, 0.05, 30)), -1).reshape(-1, 2)\n"
            "dst = np.c_[g, 0.5 + 0.1 * (g ** 2).sum(1)]\n"
            "n = np.tile([0.0, 0.0, 1.0], (len(dst), 1))\n"
            "T, fit, rmse = rigid.icp_refine(dst[::7] + [0, 0, 0.001], dst, n, np.eye(4), 0.004)\n"
            "assert fit > 0.9 and abs(T[2, 3] + 0.001) < 2e-4, (T, fit)")
    loaded = _loaded_after(code)
    assert "scipy" not in loaded, loaded


def test_complete_head_mouth_sets_need_no_scipy_spatial():
    # the tongue's gums by OpenCV's k-d tree: complete-head loads scipy.sparse, not scipy.spatial
    code = ("import numpy as np, types\nfrom hifihead.head import accessories as A\n"
            "m = types.SimpleNamespace(mean=np.random.default_rng(0).normal(0, 0.01, (50, 3)).astype(np.float32),\n"
            "                          vertex_sets={'teeth': np.arange(20), 'gums_tongue': np.arange(20, 50)})\n"
            "s = A.mouth_sets(m, np.ones(50))\n"
            "assert len(s['lower']) == 50 and 0 < len(s['tongue']) <= 30, s")
    assert "scipy.spatial" not in _loaded_after(code)


def test_hair_shading_needs_no_torch():
    code = ("import numpy as np\nfrom hifihead.hair.estimate import irradiance\n"
            "irradiance(np.array([[0.0, 0.0, 1.0]]), np.eye(9, 3))")
    assert "torch" not in _loaded_after(code)


def test_regional_fit_needs_no_torch():
    # the de-lighting's SH basis and the bases' float16 GEMV in numpy/OpenCV (torch: ~1.2 s)
    code = ("import numpy as np\nfrom hifihead.texture.delight import irradiance\nfrom hifihead.texture import regional\n"
            "from hifihead.texture.pipeline import single_threaded\n"
            "with single_threaded():\n    irradiance(np.array([[0.0, 0.0, 1.0]]), np.eye(3, 9).reshape(-1))")
    assert "torch" not in _loaded_after(code)


def test_open3d_comes_without_its_ml_package():
    # hifihead.o3d holds back open3d.ml (scikit-learn + pandas: half of open3d's import)
    loaded = _loaded_after("from hifihead.render import raycast\nfrom hifihead.register import surface")
    assert "open3d" in loaded and "sklearn" not in loaded and "pandas" not in loaded, loaded
    # ... and leaves the real package to a later import, which needs scikit-learn and pandas
    # (./run.sh installs Open3D without them: requirements-nodeps.txt)
    _loaded_after("from hifihead.o3d import o3d\ntry:\n    import open3d.ml\n    assert open3d.ml.datasets\n"
                  "except ModuleNotFoundError as e:\n    assert e.name.split('.')[0] in ('sklearn', 'pandas'), e")


def test_open3d_comes_without_its_plotly_viewer():
    # hifihead.o3d holds back open3d.visualization.draw_plotly (Dash + Plotly); its functions
    # load the real module when called
    loaded = _loaded_after("from hifihead.o3d import o3d\nassert callable(o3d.visualization.draw_plotly)\n"
                           "import importlib.util\nassert importlib.util.find_spec('open3d.visualization.draw_plotly')")
    assert "open3d" in loaded and "dash" not in loaded, loaded


def test_mediapipe_comes_with_only_the_solutions_used():
    # hifihead.mp holds back the Tasks API and the solutions no stage uses (matplotlib with the
    # drawing utilities); the segmentation and face mesh work, and the real modules stay importable
    code = ("import numpy as np\nfrom hifihead.mp import mp\n"
            "s = mp.solutions.selfie_segmentation.SelfieSegmentation(model_selection=0)\n"
            "assert s.process(np.zeros((64, 64, 3), np.uint8)).segmentation_mask.shape == (64, 64)\n"
            "f = mp.solutions.face_mesh.FaceMesh(static_image_mode=True)\nf.process(np.zeros((64, 64, 3), np.uint8))\n"
            "assert not hasattr(mp, 'tasks') and not hasattr(mp.solutions, 'pose')\n"
            "assert not [m for m in sys.modules if m.startswith(('mediapipe.tasks', 'mediapipe.python.solutions.pose'))]")
    loaded = _loaded_after(code)
    assert "mediapipe" in loaded and "matplotlib" not in loaded, loaded
    assert "matplotlib" in _loaded_after("from hifihead.mp import mp\nimport matplotlib.pyplot as plt\nassert plt.figure")
    _loaded_after("from hifihead.mp import mp\nimport mediapipe.tasks.python.vision as vision\nassert vision.FaceLandmarker\n"
                  "from mediapipe.python.solutions import pose\nassert mp.solutions.pose.Pose")


def test_the_snakefiles_helpers_import_no_numpy():
    # rules/common.smk asks ict_source while Snakemake parses the workflow (every run, dry or not)
    probe = ("import sys\nfrom hifihead.model.ict_source import locate_source\n"
             "assert 'numpy' not in sys.modules and 'scipy' not in sys.modules, sorted(sys.modules)")
    assert _loaded_after(probe) == []


def test_a_valid_document_needs_no_jsonschema():
    # the compiled check passes it; jsonschema is imported only to word a violation
    probe = ("import yaml\nfrom hifihead import schemas\nfrom hifihead.errors import InputError\n"
             f"config = yaml.safe_load(open({str(REPO / 'config.yaml')!r}))\n"
             "schemas.validate(config, schemas.SCHEMA_DIR / 'config.schema.json', 'config.yaml')\n"
             "assert 'jsonschema' not in sys.modules\n"
             "try:\n    schemas.validate_format({'format': 'hifihead.capture/1'}, 'hifihead.capture/1', 'x.json')\n"
             "except InputError as e:\n    assert 'required' in str(e), e\nelse:\n    raise AssertionError\n"
             "assert 'jsonschema' in sys.modules\nsys.modules.pop('jsonschema')   # leaves the probe's list empty")
    assert _loaded_after(probe) == []
