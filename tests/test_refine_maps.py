"""hifihead refine-maps: outputs per the contract, and one error line for bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from hifihead import artefacts
from hifihead.cli import cli
from hifihead.refine import package
from hifihead.refine.networks import Generator, GeneratorSpec

R = 64


def _nets(folder, resolution=R, seed=0):
    torch.manual_seed(seed)
    a, n = Generator(GeneratorSpec(3, 3, 8, 1, 8)), Generator(GeneratorSpec(6, 3, 8, 1, 8))
    for g in (a, n):                        # a non-trivial residual (the head starts at zero)
        torch.nn.init.normal_(g.head.weight, std=0.01)
    yy, xx = np.mgrid[:resolution, :resolution]
    face = (yy - resolution / 2) ** 2 + (xx - resolution / 2) ** 2 < (0.4 * resolution) ** 2
    manifest = {"source": {"population": "p", "n_heads": 2},
                "training": {"settings": {}, "steps": 0, "seconds": 0.0, "history": []}}
    package.save(folder, a.to_arrays(), n.to_arrays(), face, manifest, None)
    return face


def _regional(folder, resolution=R):
    rng = np.random.default_rng(0)
    folder.mkdir()
    albedo = rng.uniform(0.1, 0.6, (resolution, resolution, 3)).astype(np.float32)
    normal = np.dstack([rng.normal(0, 0.1, (resolution, resolution, 2)), np.ones((resolution, resolution))])
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    artefacts.write_exr(folder / "albedo_2048.exr", albedo)
    artefacts.write_exr(folder / "normal_2048.exr", normal.astype(np.float32))
    (folder / "regional-fit.json").write_text(json.dumps({"format": "hifihead.regional-fit/1",
                                                          "resolution": {"lo": resolution // 4, "hi": resolution}}))
    return albedo, normal


@pytest.fixture()
def setup(tmp_path):
    face = _nets(tmp_path / "nets")
    albedo, normal = _regional(tmp_path / "regional")
    return tmp_path, face, albedo, normal


def _run(args):
    from click.testing import CliRunner
    return CliRunner().invoke(cli, args)


def test_refine_maps_writes_contract_outputs(setup):
    tmp, face, albedo, normal = setup
    out = tmp / "out"
    r = _run(["refine-maps", str(tmp / "regional"), "--out", str(out), "--networks", str(tmp / "nets"),
              "--tile", "32", "--overlap", "8", "--threads", "1", "--normals", "network"])
    assert r.exit_code == 0, r.output
    doc = artefacts.read_json(out / "refine-maps.json", "hifihead.refine-maps/1")
    assert doc["resolution"] == R and doc["tiles"]["albedo"] >= 4 and doc["tiles"]["normal"] >= 4
    a, n = artefacts.read_exr(out / "albedo.exr"), artefacts.read_exr(out / "normal.exr")
    assert a.shape == n.shape == (R, R, 3)
    assert np.allclose(np.linalg.norm(n, axis=-1), 1, atol=2e-3)
    # the face changed, the far corner passed through
    assert np.abs(a - albedo)[face].mean() > 1e-4
    assert np.allclose(a[:3, :3], albedo[:3, :3], atol=2e-3)
    assert artefacts.read_image(out / "albedo.png").shape == (R, R, 3)
    assert artefacts.read_image(out / "normal.png").shape == (R, R, 3)


def test_refine_maps_passes_the_fitted_normals_through_by_default(setup):
    tmp, face, albedo, normal = setup
    out = tmp / "out"
    r = _run(["refine-maps", str(tmp / "regional"), "--out", str(out), "--networks", str(tmp / "nets"),
              "--tile", "32", "--overlap", "8", "--threads", "1"])
    assert r.exit_code == 0, r.output
    doc = artefacts.read_json(out / "refine-maps.json", "hifihead.refine-maps/1")
    assert doc["normals"] == "fit" and doc["tiles"]["normal"] == 0
    n = artefacts.read_exr(out / "normal.exr")
    assert np.abs(n - normal).max() < 2e-3                       # half-float EXR
    assert np.abs(artefacts.read_exr(out / "albedo.exr") - albedo)[face].mean() > 1e-4


def _fails(args, out, match):
    r = _run(args)
    assert r.exit_code == 2, r.output
    lines = [x for x in r.output.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and match in lines[0], r.output
    assert not out.exists()


def test_bad_inputs_give_one_error_line(setup):
    tmp, *_ = setup
    out = tmp / "out"
    base = ["--out", str(out), "--networks", str(tmp / "nets")]
    _fails(["refine-maps", str(tmp / "nowhere"), *base], out, "regional-fit folder not found")
    _nets(tmp / "nets128", resolution=128)
    _fails(["refine-maps", str(tmp / "regional"), "--out", str(out), "--networks", str(tmp / "nets128")], out,
           "trained at 128 px")
    _fails(["refine-maps", str(tmp / "regional"), "--out", str(out), "--networks", str(tmp / "no-nets")], out,
           "networks folder not found")
    # a folder of the previous format (torch pickles)
    doc = json.loads((tmp / "nets" / "refine.json").read_text())
    (tmp / "nets" / "refine.json").write_text(json.dumps({**doc, "format": "hifihead.refine-networks/1"}))
    _fails(["refine-maps", str(tmp / "regional"), *base], out, "expected 'hifihead.refine-networks/2'")
    # foreign (but readable) weights with a matching checksum; then a file that is no npz
    for content, match in (({"weight": np.zeros(3)}, "not the normal network of its spec"),
                           (None, "not a normal network")):
        if content is None:
            (tmp / "nets" / "normal_net.npz").write_bytes(b"not a network")
        else:
            np.savez(tmp / "nets" / "normal_net.npz", **content)
        doc["sha256"]["normal"] = package.sha256(tmp / "nets" / "normal_net.npz")
        (tmp / "nets" / "refine.json").write_text(json.dumps(doc))
        _fails(["refine-maps", str(tmp / "regional"), *base], out, match)
    # a truncated file
    (tmp / "nets" / "albedo_net.npz").write_bytes((tmp / "nets" / "albedo_net.npz").read_bytes()[:100])
    _fails(["refine-maps", str(tmp / "regional"), *base], out, "checksum")


def test_refine_maps_on_the_cpu_imports_no_torch(setup):
    """CPU inference is numpy's (refine/forward.py): torch's import would be most of the stage."""
    import subprocess
    import sys

    tmp, *_ = setup
    code = ("import sys; from hifihead.cli import cli; "
            f"sys.argv = ['hifihead', 'refine-maps', {str(tmp / 'regional')!r}, '--out', {str(tmp / 'out')!r}, "
            f"'--networks', {str(tmp / 'nets')!r}, '--tile', '32', '--overlap', '8', '--device', 'cpu']\n"
            "try:\n    cli()\nexcept SystemExit as e:\n    assert not e.code, e.code\n"
            "assert 'torch' not in sys.modules, 'torch imported'")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert (tmp / "out" / "albedo.exr").is_file()
