"""hifihead report: the page over a capture's stage folders, its robustness and its looks."""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import numpy as np

from hifihead import artefacts, schemas
from hifihead.report import collect

from conftest import missing_input


def _doc(path, doc, fmt):
    """A stage document as the stage would write it (only the fields the report reads)."""
    path.write_text(json.dumps({"format": fmt, **doc}))


def _capture(root):
    """A small capture folder: ingest, select-frames and optimize present (tiny pictures),
    regional-fit interrupted (unreadable JSON), the later stages not run."""
    rng = np.random.default_rng(0)
    img = lambda h, w: rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    (root / "capture").mkdir(parents=True)
    _doc(root / "capture" / "capture.json",
                         {"source": {"kind": "record3d", "path": "x.r3d"}, "mode": "video", "frames": [{}] * 3,
                          "rotation_to_upright": 90}, "hifihead.capture/1")
    (root / "views").mkdir()
    artefacts.write_image(root / "views" / "contact_sheet.png", img(40, 160))
    _doc(root / "views" / "report.json",
                         {"n_frames": 3, "counts": {"faces": 3, "selected": 1, "by_reason": {"blurred": 2}},
                          "groups_found": ["front"], "groups_missing": ["left"],
                          "timings_s": {"landmarks": 1.5, "depth": 0.5, "total": 2.25}},
                         "hifihead.select-frames-report/1")
    (root / "optimize" / "overlays").mkdir(parents=True)
    artefacts.write_image(root / "optimize" / "overlays" / "front.png", img(30, 30))
    artefacts.write_image(root / "optimize" / "albedo.png", img(64, 64))
    _doc(root / "optimize" / "optimize.json",
                         {"views_used": [{"group": "front"}], "final_losses": {"depth": 0.5},
                          "identity_cosine": {"init": 0.5, "final": 0.7}, "notes": ["a fallback was taken"],
                          "timings": {"forward_s": 1.0, "forward_cpu_s": 1.1, "total_s": 3.5}}, "hifihead.optimize/1")
    (root / "regional-fit").mkdir()
    (root / "regional-fit" / "regional-fit.json").write_text("{ truncated")
    return root


def test_timings_from_both_conventions():
    assert collect.total_seconds({"timings_s": {"a": 1.0, "b": 2.0, "total": 3.5}}) == (3.5, {"a": 1.0, "b": 2.0})
    assert collect.total_seconds({"timings": {"a_s": 1.0, "a_cpu_s": 9.0, "total_s": 2.0}}) == (2.0, {"a": 1.0})
    assert collect.total_seconds({"timings": {"a_s": 1.0, "b_s": 0.5}}) == (1.5, {"a": 1.0, "b": 0.5})
    assert collect.total_seconds({}) == (None, {})


def test_report_lists_every_stage_and_survives_broken_ones(tmp_path, run_cli):
    cap = _capture(tmp_path / "demo")
    r = run_cli("report", cap, "--out", cap / "report")
    assert r.exit_code == 0, r.output
    doc = artefacts.read_json(cap / "report" / "report.json", "hifihead.report/1")
    schemas.validate_format(doc, "hifihead.report/1")
    status = {s["stage"]: s["status"] for s in doc["stages"]}
    assert status["ingest"] == status["select-frames"] == status["optimize"] == "done"
    assert status["regional-fit"] == "unreadable" and status["export"] == "not run"
    by = {s["stage"]: s for s in doc["stages"]}
    assert by["select-frames"]["seconds"] == 2.25 and by["optimize"]["seconds"] == 3.5
    assert by["optimize"]["notes"] == ["a fallback was taken"]
    page = (cap / "report" / "index.html").read_text()
    # self-contained: pictures are embedded, links point at the full-size files beside
    assert page.count('src="data:image/') == 3
    assert 'href="../views/contact_sheet.png"' in page
    assert not re.search(r'src="(?!data:)', page)
    assert "a fallback was taken" in page and "not run" in page


def test_bad_capture_folders_fail_cleanly(tmp_path, run_cli):
    r = run_cli("report", tmp_path / "missing", "--out", tmp_path / "out")
    assert r.exit_code == 2 and "not a folder" in r.output and not (tmp_path / "out").exists()
    (tmp_path / "empty").mkdir()
    r = run_cli("report", tmp_path / "empty", "--out", tmp_path / "out")
    assert r.exit_code == 2 and "no stage folder" in r.output and not (tmp_path / "out").exists()


def test_page_opens_from_disk_in_chromium(tmp_path, run_cli):
    """Opened from disk (file://) in headless Chromium, every picture decodes."""
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        missing_input("chromium is not installed (./run.sh setup installs it)")
    cap = _capture(tmp_path / "demo")
    assert run_cli("report", cap, "--out", cap / "report").exit_code == 0
    r = subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=5000",
                        "--dump-dom", (cap / "report" / "index.html").as_uri()],
                       capture_output=True, text=True, timeout=120)
    m = re.search(r'data-images="([^"]+)"', r.stdout)
    assert m is not None, r.stderr[-2000:]
    assert m.group(1) == "ok 3", m.group(1)


def test_embedded_viewer_shows_the_head_from_disk(ict_model_dir, tmp_path, run_cli):
    """With an export in the capture folder, the page opened from disk shows the head in its
    inlined three.js viewer: the viewer's background surrounds non-background pixels."""
    from hifihead.export import web
    from test_export import make_ict_rig, textures_of

    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None or web.missing_tools() is not None:
        missing_input("chromium or three.js not installed (./run.sh setup installs them)")
    cap = _capture(tmp_path / "demo")
    rig = make_ict_rig(ict_model_dir, tmp_path / "rig", size=32)
    assert run_cli("export", rig, "--textures", textures_of(rig), "--out", cap / "export").exit_code == 0
    assert run_cli("report", cap, "--out", cap / "report").exit_code == 0
    shot = tmp_path / "page.png"
    subprocess.run([browser, "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                    "--virtual-time-budget=20000", f"--screenshot={shot}", "--window-size=1100,1300",
                    (cap / "report" / "index.html").as_uri()], capture_output=True, timeout=180)
    img = artefacts.read_image(shot)[..., :3].astype(int)
    bg = np.all(np.abs(img - [0x2B, 0x2F, 0x36]) <= 2, axis=-1)       # the viewer's background colour
    assert bg.sum() > 10000, "the viewer did not render"
    ys, xs = np.nonzero(bg)
    box = img[ys.min():ys.max(), xs.min():xs.max()]
    h, w = box.shape[:2]
    centre = box[h // 3: 2 * h // 3, w // 4: w // 2]                  # the canvas's middle (sliders on the right)
    head = ~np.all(np.abs(centre - [0x2B, 0x2F, 0x36]) <= 2, axis=-1)
    assert head.mean() > 0.5, head.mean()
