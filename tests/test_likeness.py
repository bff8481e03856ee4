"""Likeness by ranking (score.likeness, score.stills): the ranking rule, the LBP descriptor,
and a small gallery of simulated capture photos in which another photo and a still render of
a person find that person's photo first."""

from __future__ import annotations

import numpy as np
import pytest

from hifihead import artefacts
from hifihead.score import likeness, stills


def test_rank_counts_strictly_closer_others():
    d = np.array([0.5, 0.1, 0.9, 0.3])
    assert likeness.rank(d, 1) == (0.0, True)
    pct, top1 = likeness.rank(d, 0)
    assert pct == pytest.approx(100 * 2 / 3) and not top1
    assert likeness.rank(d, 2) == (100.0, False)
    # a tie is not a top-1, but nobody is strictly closer
    assert likeness.rank(np.array([0.2, 0.2, 0.7]), 0) == (0.0, False)


def test_lbp_codes_and_histograms():
    flat = np.full((12, 12), 7.0)
    # every neighbour >= centre: code 255, a uniform pattern (the last of the 58)
    assert (likeness.lbp_codes(flat) == 57).all()
    ramp = np.tile(np.arange(12.0), (12, 1))          # brighter to the right
    codes = likeness.lbp_codes(ramp)
    assert len(np.unique(codes)) == 1 and codes[0, 0] < 58      # one uniform edge pattern
    noise = np.random.default_rng(0).random((40, 40))
    assert (likeness.lbp_codes(noise) == 58).any()               # non-uniform codes exist
    h = likeness.lbp_histograms(noise, grid=4)
    assert h.shape == (16, 59) and np.allclose(h.sum(axis=1), 1)
    assert likeness.chi_square(h, h) == 0
    ramp_h = likeness.lbp_histograms(np.tile(np.arange(40.0), (40, 1)), grid=4)
    assert likeness.chi_square(h, ramp_h) > 1


@pytest.fixture(scope="module")
def gallery_photos(ict_model, ict_model_dir, tmp_path_factory):
    """Four population heads: one capture photo each (the gallery), plus for heads 0 and 1
    a photo of another capture session and a still render (the probes)."""
    from hifihead.synth import population, scene
    from hifihead.synth.simulator import TRUEDEPTH_PORTRAIT

    out = tmp_path_factory.mktemp("likepop")
    population.generate(ict_model_dir, out, n=4, seed=21, resolution=256)
    photos, probes = [], {}
    for i in range(4):
        sub = out / "subjects" / f"{i:04d}"
        head = scene.head_from_subject(sub, ict_model)
        img, _, _ = stills.capture_photo(head, 100 + i)
        photos.append(img)
        if i < 2:
            other, _, T = stills.capture_photo(head, 900 + i)
            v = artefacts.read_ply(sub / "mesh.ply")["vertices"].astype(np.float64)
            g = stills.generic_head(ict_model, v, artefacts.read_exr(sub / "albedo.exr")[..., :3], str(sub))
            probes[i] = {"other": other, "render": stills.still_render(g, T, TRUEDEPTH_PORTRAIT, stills.still_lighting())}
    return photos, probes


def test_own_photo_ranks_first(gallery_photos):
    photos, probes = gallery_photos
    describer = likeness.FaceDescriber()
    feats = [describer.describe(p) for p in photos]
    assert all(f is not None for f in feats)
    gallery = likeness.Gallery.of(feats)
    for i, kinds in probes.items():
        for kind, img in kinds.items():
            f = describer.describe(img)
            assert f is not None, kind
            d = likeness.distances(f, gallery)
            for feat in ("sface", "lbp"):
                assert likeness.rank(d[feat], i) == (0.0, True), (i, kind, feat, d[feat])
                # and the same distances rank someone else's photo behind it
                assert likeness.rank(d[feat], 1 - i)[0] > 0, (i, kind, feat)
    describer.close()
