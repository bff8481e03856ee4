"""hifihead export: GLB writer, UV-seam splitting, morph targets, OBJ, head.json, bad input.

The rig stage is not needed: ``make_ict_rig`` builds a rig folder from the ICT model itself
(neutral = the mean, targets = ICT's expressions under ARKit names with split halves merged)
and a head-textures folder beside it (tiny synthetic maps, the materials per UV tile). The browser and validator checks
are in test_export_web.py.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from hifihead import artefacts
from hifihead.export import glb
from hifihead.export.meshes import MORPH_EPS_M, tangents
from hifihead.model import ict, package


# ARKit's 52 blendshapes in ARKit's order (ARFaceAnchor.BlendShapeLocation)
ARKIT = ["eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft", "eyeSquintLeft",
         "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight",
         "eyeSquintRight", "eyeWideRight", "jawForward", "jawLeft", "jawRight", "jawOpen", "mouthClose",
         "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight", "mouthSmileLeft", "mouthSmileRight",
         "mouthFrownLeft", "mouthFrownRight", "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft",
         "mouthStretchRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
         "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
         "mouthUpperUpRight", "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft",
         "browOuterUpRight", "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "noseSneerLeft",
         "noseSneerRight", "tongueOut"]
# (material, parts, tile, alpha, albedo RGB(A)) of the fixture, per the contract's UV tiles
MATERIALS = [
    ("skin", ["face"], 0, "OPAQUE", (200, 150, 125)),
    ("eyes", ["eyeball_left", "eyeball_right"], 0, "OPAQUE", (235, 235, 230)),
    ("scalp", ["head_neck", "mouth_socket", "eye_socket_left", "eye_socket_right"], 1, "OPAQUE", (190, 140, 118)),
    ("gums_tongue", ["gums_tongue"], 2, "OPAQUE", (170, 60, 70)),
    ("teeth", ["teeth"], 3, "OPAQUE", (240, 235, 215)),
    ("lacrimal_left", ["lacrimal_left"], 4, "OPAQUE", (220, 130, 130)),
    ("lacrimal_right", ["lacrimal_right"], 5, "OPAQUE", (220, 130, 130)),
    ("eyelashes", ["eyelashes_left", "eyelashes_right"], 6, "MASK", (30, 22, 18, 255)),
]
REFERENCE = {"group": "front", "frame": 22, "camera": "upright",
             "model_to_camera": [1, 0, 0, 0.01, 0, -1, 0, 0.02, 0, 0, -1, 0.45, 0, 0, 0, 1]}


def ict_targets(model: package.MorphableModel) -> np.ndarray:
    """(52, N, 3) ARKit targets from ICT's expressions: copied, split halves summed, tongueOut
    zero (the rig stage authors it; zero here exercises targets that move nothing)."""
    names = [ict.arkit_name(n) for n in model.expression_names]
    out = np.zeros((len(ARKIT), model.n_vertices, 3), np.float32)
    for e, name in enumerate(names):
        if name is not None:
            out[ARKIT.index(name)] += model.expressions[e]
    return out


def _texture(size: int, rgba: tuple[int, ...], seed: int) -> np.ndarray:
    """A small map: the colour with a little deterministic texture (so renders show shading)."""
    rng = np.random.default_rng(seed)
    img = np.empty((size, size, len(rgba)), np.uint8)
    noise = rng.integers(-12, 13, (size, size, 1))
    img[:] = np.clip(np.array(rgba) + noise * (np.arange(len(rgba)) < 3), 0, 255)
    return img


def textures_of(rig: Path) -> Path:
    """The head-textures folder ``make_ict_rig`` writes beside a rig folder (as in a capture's
    results folder)."""
    return rig.parent / "head-textures"


def make_ict_rig(model_dir: Path, root: Path, size: int = 64, albedo0: Path | None = None) -> Path:
    """A rig folder (schema layout) of the ICT mean with ICT's expressions, and its
    head-textures folder beside it (``textures_of``) with maps of ``size`` pixels
    (``albedo0``: a real tile-0 albedo PNG instead of the synthetic one)."""
    model = package.load(model_dir)
    root.mkdir(parents=True, exist_ok=True)
    artefacts.write_ply(root / "neutral.ply", model.mean, model.triangles)
    np.save(root / "targets.npy", ict_targets(model))
    tex_root = textures_of(root)
    (tex_root / "textures").mkdir(parents=True, exist_ok=True)
    flat = np.zeros((size, size, 3), np.uint8)
    flat[:] = (128, 128, 255)
    mats = []
    for i, (name, parts, tile, alpha, rgba) in enumerate(MATERIALS):
        albedo = f"textures/{name}_albedo.png"
        if name == "skin" and albedo0 is not None:
            shutil.copyfile(albedo0, tex_root / albedo)
        else:
            img = _texture(size, rgba, i)
            if len(rgba) == 4:                       # lashes: strands of coverage along u
                img[:, :, 3] = np.where(np.arange(size) % 4 < 2, 255, 0)[None, :]
            artefacts.write_image(tex_root / albedo, img)
        normal = None
        if alpha == "OPAQUE" and name not in ("eyes",):
            normal = f"textures/tile{tile}_normal.png"
            if not (tex_root / normal).exists():
                artefacts.write_image(tex_root / normal, flat)
        mats.append({"name": name, "parts": parts, "tile": tile, "albedo": albedo, "normal": normal, "alpha": alpha})
    table = {}
    for n in ARKIT:
        src = [e for e in model.expression_names if ict.arkit_name(e) == n]
        table[n] = {"ict": src or None, "how": "authored" if not src else ("merged" if len(src) > 1 else "copied")}
    eyes = {side: model.mean[model.vertex_sets[f"eyeball_{side}"]].mean(axis=0).tolist() for side in ("left", "right")}
    doc = {"head": "fixture: the ICT mean", "model": str(Path(model_dir).resolve()), "method": "additive",
           "targets": ARKIT, "name_table": table, "eye_centres": eyes, "jaw_pivot": [0.0, -0.02, -0.03],
           "reference": REFERENCE,
           "metrics": {"lid_gap_mm": {"eyeBlinkLeft": 0.0, "eyeBlinkRight": 0.0}, "lip_gap_mm": {"mouthClose": 0.0},
                       "self_intersections": {}, "eye_penetration_mm": {}},
           "timings": {}}
    artefacts.write_json(root / "rig.json", {"format": "hifihead.rig/2", **doc})
    artefacts.write_json(tex_root / "textures.json", {
        "format": "hifihead.head-textures/1", "model": str(Path(model_dir).resolve()), "materials": mats,
        "metrics": {"texture_seam_max_8bit": {}}, "timings": {}})
    return root


@pytest.fixture(scope="session")
def ict_rig(ict_model_dir, tmp_path_factory) -> Path:
    return make_ict_rig(ict_model_dir, tmp_path_factory.mktemp("rig") / "rig")


@pytest.fixture(scope="session")
def exported(ict_rig, tmp_path_factory, run_cli_session) -> Path:
    _need_three()
    out = tmp_path_factory.mktemp("export") / "export"
    r = run_cli_session("export", ict_rig, "--textures", textures_of(ict_rig), "--out", out)
    assert r.exit_code == 0, r.output
    return out


@pytest.fixture(scope="session")
def run_cli_session():
    from click.testing import CliRunner

    from hifihead.cli import cli

    def run(*args):
        return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)

    return run


def _need_three():
    from hifihead.export import web

    if not (web.node_modules() / "three" / "build" / "three.module.js").is_file():
        pytest.skip(f"three.js not installed in {web.node_modules()} (./run.sh setup runs npm ci)")


# --- the GLB writer on its own ------------------------------------------------------------

def test_glb_round_trip_of_dense_sparse_and_zero_accessors():
    b = glb.GlbBuilder()
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    a_pos = b.accessor(pos, bounds=True)
    a_idx = b.accessor(np.array([0, 1, 2, 0, 2, 3], np.uint16), glb.ELEMENT_ARRAY_BUFFER)
    a_sp = b.sparse_vec3(4, np.array([1, 3]), np.array([[0.5, -1, 0], [0, 0, 2]], np.float32))
    a_zero = b.sparse_vec3(4, np.array([], int), np.zeros((0, 3), np.float32))
    b.mesh("m", [{"attributes": {"POSITION": a_pos}, "indices": a_idx, "mode": glb.TRIANGLES,
                  "targets": [{"POSITION": a_sp}, {"POSITION": a_zero}]}], ["up", "none"])
    data = b.to_bytes()
    assert len(data) % 4 == 0
    doc, binary = glb.read_glb(data)
    assert doc["asset"]["version"] == "2.0" and doc["meshes"][0]["extras"]["targetNames"] == ["up", "none"]
    np.testing.assert_array_equal(glb.read_accessor(doc, binary, a_pos), pos)
    np.testing.assert_array_equal(glb.read_accessor(doc, binary, a_idx), [0, 1, 2, 0, 2, 3])
    sp = glb.read_accessor(doc, binary, a_sp)
    np.testing.assert_array_equal(sp, [[0, 0, 0], [0.5, -1, 0], [0, 0, 0], [0, 0, 2]])
    assert doc["accessors"][a_sp]["min"] == [0, -1, 0] and doc["accessors"][a_sp]["max"] == [0.5, 0, 2]
    assert doc["accessors"][a_zero]["sparse"]["count"] == 1      # one explicit zero (Assimp reads no buffer-less accessor)
    np.testing.assert_array_equal(glb.read_accessor(doc, binary, a_zero), np.zeros((4, 3)))
    assert all(v["byteOffset"] % 4 == 0 for v in doc["bufferViews"])


def test_tangents_follow_u_and_bitangent_follows_v_up():
    # a quad in the xy plane, u along +x, v (as stored, up) along +y; glTF stores 1 - v
    p = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    n = np.tile([0, 0, 1], (4, 1)).astype(np.float32)
    uv_up = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    tri = np.array([[0, 1, 2], [0, 2, 3]])
    t = tangents(p, n, np.stack([uv_up[:, 0], 1 - uv_up[:, 1]], 1), tri)
    np.testing.assert_allclose(t[:, :3], np.tile([1, 0, 0], (4, 1)), atol=1e-6)
    assert (t[:, 3] == 1).all()                       # cross(n, t) = +y = +v: w = +1
    mirrored = tangents(p, n, np.stack([1 - uv_up[:, 0], 1 - uv_up[:, 1]], 1), tri)
    np.testing.assert_allclose(mirrored[:, :3], np.tile([-1, 0, 0], (4, 1)), atol=1e-6)
    assert (mirrored[:, 3] == -1).all()               # u mirrored: the bitangent sign flips


# --- the export of the ICT fixture --------------------------------------------------------

def test_export_writes_a_glb_with_named_meshes_and_targets(exported, ict_model):
    doc, binary = glb.read_glb((exported / "head.glb").read_bytes())
    names = [m["name"] for m in doc["meshes"]]
    assert names == ["head", "eyeball_left", "eyeball_right", "teeth", "gums_tongue", "eyelashes"]
    for m in doc["meshes"]:
        assert m["extras"]["targetNames"] == ARKIT and len(m["weights"]) == 52
        assert all(len(p["targets"]) == 52 for p in m["primitives"])
    head = doc["meshes"][0]
    assert len(head["primitives"]) == 2                     # UDIM tiles 0 and 1
    # every material with a normal map has TANGENT; textures embedded as PNG
    for p in (p for m in doc["meshes"] for p in m["primitives"]):
        mat = doc["materials"][p["material"]]
        assert ("TANGENT" in p["attributes"]) == ("normalTexture" in mat)
        uv = glb.read_accessor(doc, binary, p["attributes"]["TEXCOORD_0"])
        assert uv.min() >= 0 and uv.max() <= 1              # u - tile, 1 - v
    assert all(im["mimeType"] == "image/png" for im in doc["images"])
    # the seams were split: more vertices than the rig's exported ones, as many as unique (vertex, uv) pairs
    m = ict_model
    face = np.isin(m.triangle_part, [m.part_names.index(p) for p in ("face", "head_neck", "mouth_socket",
                                                                      "eye_socket_left", "eye_socket_right")])
    tile = np.floor(m.uv[m.triangle_uv[face], 0].mean(1))
    pairs = sum(len(np.unique(m.triangles[face][tile == t].ravel() * len(m.uv) + m.triangle_uv[face][tile == t].ravel()))
                for t in (0, 1))
    n_head = sum(doc["accessors"][p["attributes"]["POSITION"]]["count"] for p in head["primitives"])
    assert n_head == pairs > len(np.unique(m.triangles[face]))


def test_morph_offsets_follow_the_split_and_drop_only_invisible_ones(exported, ict_rig, ict_model):
    doc, binary = glb.read_glb((exported / "head.glb").read_bytes())
    targets = np.load(ict_rig / "targets.npy")
    mean = ict_model.mean
    head = doc["meshes"][0]
    k = ARKIT.index("jawOpen")
    for prim in head["primitives"]:
        pos = glb.read_accessor(doc, binary, prim["attributes"]["POSITION"])
        delta = glb.read_accessor(doc, binary, prim["targets"][k]["POSITION"])
        # identify each split vertex's rig vertex by its position (the mean's vertices are distinct)
        from scipy.spatial import cKDTree
        d, idx = cKDTree(mean).query(pos)
        assert d.max() < 1e-7
        err = np.linalg.norm(delta - targets[k, idx], axis=1)
        assert err.max() <= MORPH_EPS_M * 1.0001              # stored exactly or dropped below 0.01 mm
        assert np.abs(delta).max() > 0.005                    # the jaw really opens (mm-scale offsets kept)
    # sparse storage: the whole file stays small (fixture maps are tiny)
    size = (exported / "head.glb").stat().st_size
    assert size < 12e6, size


def test_head_json_obj_and_viewer(exported):
    doc = artefacts.read_json(exported / "head.json", "hifihead.export/1")
    assert doc["targets"] == ARKIT
    assert doc["reference"]["model_to_camera"] == REFERENCE["model_to_camera"]
    assert doc["reference"]["frame"] == 22 and doc["reference"]["camera"] == "upright"
    for f in [doc["files"]["glb"], doc["files"]["obj"], doc["files"]["mtl"], doc["files"]["viewer"],
              *doc["files"]["maps"], *doc["files"]["viewer_support"]]:
        assert (exported / f).is_file(), f
    obj = (exported / "head.obj").read_text()
    lines = obj.splitlines()
    assert sum(ln.startswith("v ") for ln in lines) == 26719
    faces = [ln for ln in lines if ln.startswith("f ")]
    exported_tris = sum(m["triangles"] for m in doc["meshes"])
    assert len(faces) == exported_tris
    n_vt = sum(ln.startswith("vt ") for ln in lines)
    idx = np.array([c.split("/") for ln in faces[::97] for c in ln.split()[1:]], int)
    assert idx[:, 0].max() <= 26719 and idx[:, 1].max() <= n_vt and idx.min() >= 1
    mtl = (exported / "head.mtl").read_text()
    for name in ("skin", "scalp", "teeth", "eyelashes"):
        assert f"newmtl {name}" in mtl
    assert "map_d textures/eyelashes_albedo.png" in mtl
    html = (exported / "viewer.html").read_text()
    assert "head.glb" in html and "three/three.module.js" in html and "http.server" in html


def test_glb_and_obj_open_in_assimp(exported):
    """Open3D's importer (Assimp) reads both files whole: every triangle, UVs and the maps."""
    o3d = pytest.importorskip("open3d")
    doc = artefacts.read_json(exported / "head.json")
    n_tri = sum(m["triangles"] for m in doc["meshes"])
    for name in ("head.glb", "head.obj"):
        mesh = o3d.io.read_triangle_mesh(str(exported / name), True)
        assert len(mesh.triangles) == n_tri and mesh.has_triangle_uvs(), name
        assert len(mesh.textures) == len(MATERIALS), name


def make_cap_hair(hair: Path) -> np.ndarray:
    """A hair folder (contract layout) holding a small cap over the scalp; returns its vertices."""
    hair.mkdir(parents=True, exist_ok=True)
    th, ph = np.meshgrid(np.linspace(0.2, 1.2, 8), np.linspace(0, 2 * np.pi, 12, endpoint=False), indexing="ij")
    v = np.stack([0.1 * np.sin(th) * np.cos(ph), 0.05 + 0.1 * np.cos(th), 0.1 * np.sin(th) * np.sin(ph)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(7), np.arange(12), indexing="ij")
    a, b, c, d = i * 12 + j, i * 12 + (j + 1) % 12, (i + 1) * 12 + j, (i + 1) * 12 + (j + 1) % 12
    tri = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    uv = np.stack([ph.ravel() / (2 * np.pi), th.ravel() / 1.2], 1)
    np.savez(hair / "hair.npz", vertices=v.astype(np.float32), normals=(v / np.linalg.norm(v, axis=1, keepdims=True)),
             uv=uv.astype(np.float32), triangles=tri.astype(np.int32))
    artefacts.write_image(hair / "hair_albedo.png", np.full((16, 16, 4), (60, 40, 20, 200), np.uint8))
    doc = {"format": "hifihead.hair/1", "style": "test-cap", "length_class": "above_ears", "fallback": None,
           "attributes": {"coverage": 1.0, "hairline_m": 0.06, "fringe": False, "volume_m": 0.01, "length_m": 0.0,
                          "length_class": "above_ears", "tie": None, "colour_linear": [0.05, 0.03, 0.02],
                          "hair_pixels": 1000},
           "colour": {"linear": [0.05, 0.03, 0.02], "eumelanin": 3.0, "pheomelanin": 0.1}, "scale": 1.0,
           "material": {"name": "hair", "albedo": "hair_albedo.png", "alpha": "MASK"},
           "metrics": {"n_vertices": len(v), "n_triangles": len(tri), "inside_vertices": 0},
           "files": {"mesh": "hair.npz", "albedo": "hair_albedo.png"}}
    (hair / "hair.json").write_text(json.dumps(doc))
    return v


def test_hair_joins_as_a_rigid_mesh(ict_rig, tmp_path, run_cli):
    _need_three()
    hair = tmp_path / "hair"
    v = make_cap_hair(hair)
    out = tmp_path / "export"
    r = run_cli("export", ict_rig, "--textures", textures_of(ict_rig), "--out", out, "--hair", hair)
    assert r.exit_code == 0, r.output
    doc, binary = glb.read_glb((out / "head.glb").read_bytes())
    m = doc["meshes"][-1]
    assert m["name"] == "hair" and "targets" not in m["primitives"][0] and "extras" not in m
    assert doc["materials"][m["primitives"][0]["material"]]["alphaMode"] == "MASK"
    np.testing.assert_allclose(glb.read_accessor(doc, binary, m["primitives"][0]["attributes"]["POSITION"]), v, atol=1e-7)
    assert "o hair" in (out / "head.obj").read_text()


def test_bald_hair_adds_no_mesh(ict_rig, tmp_path, run_cli):
    _need_three()
    hair = tmp_path / "hair"
    make_cap_hair(hair)
    np.savez(hair / "hair.npz", vertices=np.zeros((0, 3), np.float32), normals=np.zeros((0, 3), np.float32),
             uv=np.zeros((0, 2), np.float32), triangles=np.zeros((0, 3), np.int32))
    out = tmp_path / "export"
    assert run_cli("export", ict_rig, "--textures", textures_of(ict_rig), "--out", out, "--hair", hair).exit_code == 0
    doc = artefacts.read_json(out / "head.json", "hifihead.export/1")
    assert "hair" not in [m["name"] for m in doc["meshes"]] and "bald" in doc["notes"][0]
    assert "hair" not in [m["name"] for m in glb.read_glb((out / "head.glb").read_bytes())[0]["meshes"]]


# --- bad input: one error line, exit 2, nothing written ------------------------------------

def _copy_rig(src: Path, dst: Path) -> Path:
    """A copy of a rig folder and its textures folder."""
    shutil.copytree(src, dst)
    shutil.copytree(textures_of(src), textures_of(dst))
    return dst


@pytest.mark.parametrize("damage, message", [
    ("missing", "rig folder not found"),
    ("targets_shape", "targets.npy: shape (51, 26719, 3), expected (52, 26719, 3)"),
    ("texture", "texture of material 'teeth' not found"),
    ("no_textures", "textures (head-textures) folder not found"),
    ("old_rig", "expected a JSON object of format 'hifihead.rig/2'"),
    ("vertices", "vertices, the model"),
])
def test_bad_rig_is_one_error_line_and_nothing_written(ict_rig, tmp_path, run_cli, damage, message):
    rig = tmp_path / "rig"
    if damage != "missing":
        _copy_rig(ict_rig, rig)
    if damage == "targets_shape":
        np.save(rig / "targets.npy", np.load(rig / "targets.npy")[:51])
    elif damage == "texture":
        (textures_of(rig) / "textures" / "teeth_albedo.png").unlink()
    elif damage == "no_textures":
        shutil.rmtree(textures_of(rig))
    elif damage == "old_rig":                  # a rig of the format that carried its own textures
        artefacts.write_json(rig / "rig.json", {**artefacts.read_json(rig / "rig.json"), "format": "hifihead.rig/1"})
    elif damage == "vertices":
        mesh = artefacts.read_ply(rig / "neutral.ply")
        artefacts.write_ply(rig / "neutral.ply", mesh["vertices"][:100])
    out = tmp_path / "export"
    r = run_cli("export", rig, "--textures", textures_of(rig), "--out", out)
    assert r.exit_code == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], r.stderr
    assert not out.exists() and not list(tmp_path.glob(".export*"))
