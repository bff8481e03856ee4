"""hifihead model train-refine end to end on small bases (the real regional fit as inputs)."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from hifihead.cli import cli
from hifihead.refine import package
from hifihead.refine.training_data import from_bases
from hifihead.texture import bases as tb

LO, HI = 64, 256


@pytest.fixture(scope="module")
def setup(ict_model_dir, tmp_path_factory):
    from hifihead.synth import population

    root = tmp_path_factory.mktemp("refine-train")
    population.generate(ict_model_dir, root / "bases-pop", n=4, seed=2, resolution=HI)
    population.generate(ict_model_dir, root / "train-pop", n=2, seed=5, resolution=HI)
    population.generate(ict_model_dir, root / "small-pop", n=2, seed=5, resolution=HI // 2)
    res = CliRunner().invoke(cli, ["model", "build-texture-bases", str(root / "bases-pop"), "--out", str(root / "bases"),
                                   "--model", str(ict_model_dir), "--lo", str(LO), "--hi", str(HI)],
                             catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return root


def test_training_data_fits_heads_with_the_bases(setup):
    bases = tb.load(setup / "bases")
    data = from_bases(setup / "train-pop", bases)
    a, n = data.store.get(0)
    fa, fn = data.degrade(a.astype(np.float32), n.astype(np.float32), np.random.default_rng(0))
    assert fa.shape == fn.shape == (HI, HI, 3) and data.face.shape == (HI, HI)
    assert np.allclose(data.regions.sum(0)[data.face], 1, atol=1e-3)
    # the fit of an unseen head is close but smoother than the truth
    err = np.abs(fa - a)[data.face].mean()
    assert 1e-4 < err < 0.05


def test_train_refine_writes_a_loadable_package(setup):
    out = setup / "refine"
    res = CliRunner().invoke(cli, ["model", "train-refine", str(setup / "train-pop"), "--bases", str(setup / "bases"),
                                   "--out", str(out), "--steps", "12", "--patch", "32", "--batch", "2",
                                   "--calibration-heads", "4", "--quiet"],
                             catch_exceptions=False)
    assert res.exit_code == 0, res.output
    nets = package.load(out)
    assert nets.resolution == HI and nets.manifest["training"]["steps"] == 12
    assert (out / "loss_curve.png").is_file()
    # the band-energy calibration: one row of weights per region, its region map at the maps' size
    assert nets.calibration is not None and nets.calibration.weights.shape[0] == len(nets.manifest["source"]["regions"])
    assert nets.labels.shape == (HI, HI) and set(np.unique(nets.labels)) <= set(range(8)) | {255}


def test_train_refine_rejects_a_population_below_the_bases_resolution(setup):
    out = setup / "refine-small"
    res = CliRunner().invoke(cli, ["model", "train-refine", str(setup / "small-pop"), "--bases", str(setup / "bases"),
                                   "--out", str(out), "--steps", "2"])
    assert res.exit_code == 2 and "smaller than the bases' 256 px" in res.output and not out.exists()
