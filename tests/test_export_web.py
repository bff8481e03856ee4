"""The export in real tools: the Khronos glTF validator, and three.js in headless Chromium
(the shipped viewer page, served on 127.0.0.1). ./run.sh setup installs node, npm's
packages and chromium; without them these tests skip and say why."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from hifihead import artefacts
from hifihead.export import web
from hifihead.export.gltf import build_glb
from hifihead.export.meshes import build_meshes
from hifihead.export.rig_folder import load_rig

from test_export import ARKIT, make_cap_hair, make_ict_rig, textures_of

BACKGROUND = np.array([0x2B, 0x2F, 0x36])      # the viewer's clear colour
SIZE = (560, 400)                              # page size; the canvas is the page minus the 250 px panel


def _skip_without(browser: bool) -> None:
    why = web.missing_tools(browser=browser)
    if why:
        pytest.skip(why)


@pytest.fixture(scope="module")
def web_export(request, tmp_path_factory, run_cli) -> Path:
    _skip_without(browser=False)                     # before the (slow) ICT import
    tmp = tmp_path_factory.mktemp("web")
    rig = make_ict_rig(request.getfixturevalue("ict_model_dir"), tmp / "rig")
    make_cap_hair(tmp / "hair")
    out = tmp / "export"
    r = run_cli("export", rig, "--textures", textures_of(rig), "--out", out, "--hair", tmp / "hair")
    assert r.exit_code == 0, r.output
    return out


@pytest.fixture(scope="module")
def run_cli():
    from click.testing import CliRunner

    from hifihead.cli import cli

    return lambda *a: CliRunner().invoke(cli, [str(x) for x in a], catch_exceptions=False)


def test_khronos_validator_reports_no_errors(web_export):
    report = web.validate_glb(web_export / "head.glb")
    issues = report["issues"]
    listed = [(m["code"], m.get("pointer"), m["severity"]) for m in issues["messages"]]
    assert issues["numErrors"] == 0, listed
    # warnings are listed in the report; today there are none (keep it so)
    assert issues["numWarnings"] == 0, listed
    assert report["info"]["hasMorphTargets"] and report["info"]["totalVertexCount"] > 26000


def _region(img: np.ndarray, xy, half: int) -> np.ndarray:
    x, y = (int(round(c)) for c in xy)
    return img[y - half:y + half, x - half:x + half, :3].astype(np.float64)


def test_viewer_shows_the_head_and_jaw_open_moves_the_mouth(web_export, request, tmp_path):
    _skip_without(browser=True)
    lm = request.getfixturevalue("ict_model").landmarks()
    mouth, forehead = lm[48:68].mean(0), lm[19:25].mean(0) + [0, 0.03, 0]
    points = [mouth.tolist(), forehead.tolist()]
    shots = [{"name": "neutral", "weights": {}, "points": points},
             {"name": "jawOpen", "weights": {"jawOpen": 1}, "points": points}]
    r = web.screenshots(web_export, shots, tmp_path, SIZE)
    assert [m for m in r["console"] if m["type"] in ("error", "pageerror", "requestfailed")] == []
    assert r["names"] == ARKIT
    assert {"teeth", "gums_tongue", "eyelashes"} <= set(r["meshes"])   # three.js names the meshes it morphs
    neutral = artefacts.read_image(tmp_path / "neutral.png")[:, :, :3]
    jaw = artefacts.read_image(tmp_path / "jawOpen.png")[:, :, :3]
    # the head covers the canvas centre (not the background colour)
    cx, cy = (SIZE[0] - 250) / 2, SIZE[1] / 2
    centre = _region(neutral, (cx, cy), 10)
    assert np.abs(centre - BACKGROUND).sum(axis=2).min() > 30
    # jawOpen changes the mouth's pixels and leaves the forehead alone
    m_xy, f_xy = r["shots"]["neutral"]
    assert abs(m_xy[0] - cx) < 40 and m_xy[1] > cy           # the mouth projects below the centre, on the midline
    mouth_change = np.abs(_region(jaw, m_xy, 12) - _region(neutral, m_xy, 12)).mean()
    forehead_change = np.abs(_region(jaw, f_xy, 12) - _region(neutral, f_xy, 12)).mean()
    assert mouth_change > 20, mouth_change
    assert forehead_change < 2, forehead_change


def test_three_js_shades_the_tangent_frame_as_gltf_defines_it(request, tmp_path):
    """A bumpy normal map rendered with our TANGENT attribute looks like three.js's own
    tangent frame (derived from the UVs when TANGENT is absent, glTF's convention), and
    unlike the same with the bitangent sign flipped."""
    _skip_without(browser=True)
    rig_dir = make_ict_rig(request.getfixturevalue("ict_model_dir"), tmp_path / "rig", size=256)
    # tile-0 normal map: bumps in u and in v (tangent space, +Y = +v up, stored (n + 1) / 2)
    s = (np.arange(256) + 0.5) / 256
    u, v = np.meshgrid(s, 1 - s)
    n = np.stack([-0.6 * np.cos(2 * np.pi * 12 * u), -0.6 * np.cos(2 * np.pi * 12 * v), np.ones_like(u)], -1)
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    artefacts.write_image(textures_of(rig_dir) / "textures" / "tile0_normal.png",
                          np.round((n + 1) / 2 * 255).astype(np.uint8))
    rig = load_rig(rig_dir, textures_of(rig_dir))
    meshes = build_meshes(rig)
    variants = {"ours": meshes,
                "derived": [dataclasses.replace(m, primitives=[dataclasses.replace(p, tangents=None)
                                                               for p in m.primitives]) for m in meshes],
                "flipped": [dataclasses.replace(m, primitives=[dataclasses.replace(
                    p, tangents=None if p.tangents is None else p.tangents * np.float32([1, 1, 1, -1])) for p in m.primitives])
                    for m in meshes]}
    for name, ms in variants.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "head.glb").write_bytes(build_glb(rig, ms)[0])
        web.write_viewer(tmp_path / name, "head.glb")
    web.screenshots(tmp_path, [{"name": name, "weights": {}, "page": f"{name}/viewer.html"} for name in variants],
                    tmp_path, SIZE, page="ours/viewer.html")
    shots = {name: artefacts.read_image(tmp_path / f"{name}.png")[:, :SIZE[0] - 250, :3].astype(np.float64)
             for name in variants}
    face = np.abs(shots["ours"] - BACKGROUND).sum(axis=2) > 30
    d_derived = np.abs(shots["ours"] - shots["derived"]).sum(axis=2)[face].mean()
    d_flipped = np.abs(shots["ours"] - shots["flipped"]).sum(axis=2)[face].mean()
    assert d_flipped > 3 * d_derived, (d_derived, d_flipped)
