"""The GPU paths: optimize (``--set device=cuda``) and refine-maps (``--device cuda``) give
the CPU's results on a CUDA device. The CUDA tests skip where torch sees no GPU (CI, the
development machines); the device selection itself is tested everywhere."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hifihead import artefacts
from hifihead.cli import cli
from hifihead.devices import precheck, resolve, torch_device

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU (torch sees none)")


def test_device_names():
    assert torch_device("cpu") == torch.device("cpu")
    assert torch_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="auto, cpu or cuda"):
        torch_device("gpu")


def test_resolve_needs_no_torch_where_no_gpu_can_be(monkeypatch):
    assert resolve("cpu") == "cpu"
    assert resolve("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "-1")
    assert resolve("auto") == "cpu"
    with pytest.raises(ValueError, match="auto, cpu or cuda"):
        resolve("gpu")
    precheck("auto"), precheck("cpu")
    with pytest.raises(ValueError, match="no CUDA device"):
        precheck("cuda")


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message on a machine without a GPU")
def test_cuda_without_a_gpu_is_one_error_line(tmp_path):
    from click.testing import CliRunner

    from test_refine_maps import _nets, _regional

    _nets(tmp_path / "nets")
    _regional(tmp_path / "regional")
    r = CliRunner().invoke(cli, ["refine-maps", str(tmp_path / "regional"), "--out", str(tmp_path / "out"),
                                 "--networks", str(tmp_path / "nets"), "--device", "cuda"])
    assert r.exit_code == 2 and "torch sees no CUDA device" in r.output, r.output
    assert not (tmp_path / "out").exists()


def test_optimize_cuda_without_a_gpu_is_one_error_line(tmp_path, monkeypatch):
    # no CUDA device visible: the device is refused before any input is read (these do not exist)
    from click.testing import CliRunner

    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "-1")
    r = CliRunner().invoke(cli, ["optimize", str(tmp_path / "views"), str(tmp_path / "init"), "--out",
                                 str(tmp_path / "out"), "--device", "cuda"])
    assert r.exit_code == 2 and "torch sees no CUDA device" in r.output, r.output
    assert not (tmp_path / "out").exists()


def _refine(tmp_path, device: str):
    from click.testing import CliRunner

    out = tmp_path / f"out-{device}"
    r = CliRunner().invoke(cli, ["refine-maps", str(tmp_path / "regional"), "--out", str(out), "--networks",
                                 str(tmp_path / "nets"), "--tile", "32", "--overlap", "8", "--threads", "1",
                                 "--device", device])
    assert r.exit_code == 0, r.output
    doc = artefacts.read_json(out / "refine-maps.json", "hifihead.refine-maps/1")
    return doc, artefacts.read_exr(out / "albedo.exr"), artefacts.read_exr(out / "normal.exr")


@cuda
def test_refine_maps_on_cuda_matches_cpu(tmp_path):
    from test_refine_maps import _nets, _regional

    face = _nets(tmp_path / "nets")
    albedo, _ = _regional(tmp_path / "regional")
    doc_c, a_c, n_c = _refine(tmp_path, "cpu")
    doc_g, a_g, n_g = _refine(tmp_path, "cuda")
    assert doc_c["device"] == "cpu" and doc_g["device"].startswith("cuda")
    assert np.abs(a_g - albedo)[face].mean() > 1e-4            # the networks did change the face
    # same maps up to float32 summation order and the EXRs' half floats
    np.testing.assert_allclose(a_g, a_c, atol=2e-3)
    np.testing.assert_allclose(n_g, n_c, atol=2e-3)


@cuda
def test_optimize_on_cuda_matches_cpu(ict_model, ict_model_dir, tmp_path, monkeypatch):
    from hifihead.fitting import optimize as O
    from test_optimize import _run, face_error_mm, make_scene

    c_true, poses = make_scene(ict_model, tmp_path / "scene")
    used = []
    setup = O.setup

    def spy(views, model, s, device, *args, **kwargs):
        used.append(torch.device(device).type)
        return setup(views, model, s, device, *args, **kwargs)

    monkeypatch.setattr(O, "setup", spy)
    docs = {d: _run(ict_model, ict_model_dir, tmp_path / "scene", tmp_path / d, device=d) for d in ("cpu", "cuda")}
    assert used == ["cpu", "cuda"]
    errors = {}
    for d, doc in docs.items():
        front = next(v for v in doc["views_used"] if v["group"] == "front")
        errors[d] = face_error_mm(ict_model, np.asarray(doc["shape"]["identity"]),
                                  np.asarray(front["model_to_camera"]).reshape(4, 4), c_true, poses["front"])
    assert errors["cuda"] < 1.3, errors                          # the CPU test's bound
    assert abs(errors["cuda"] - errors["cpu"]) < 0.2, errors     # same fit up to float order
    np.testing.assert_allclose(docs["cuda"]["shape"]["identity"], docs["cpu"]["shape"]["identity"], atol=0.05)
