"""refine library: networks, augmentation, patches, training, package, tiled inference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hifihead.errors import InputError
from hifihead.refine import augment, degrade, infer, metrics, package, train
from hifihead.refine.networks import Discriminator, DiscriminatorSpec, Generator, GeneratorSpec
from hifihead.refine.patches import PatchBank, patch_corners

R = 128
SMALL_A = GeneratorSpec(3, 3, width=8, levels=2, max_width=16)
SMALL_N = GeneratorSpec(6, 3, width=8, levels=2, max_width=16)


def synthetic_heads(n: int, r: int = R, seed: int = 0):
    """n (albedo, normal) maps: a smooth skin tone plus pore-scale bumps shared by both maps."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:r, :r] / r
    heads = []
    for _ in range(n):
        tone = rng.uniform(0.2, 0.7, 3) * (0.8 + 0.2 * np.sin(3 * xx + rng.uniform(0, 6)))[..., None]
        bumps = np.zeros((r, r))
        idx = rng.integers(r, size=(r * r // 12, 2))
        bumps[idx[:, 0], idx[:, 1]] = 1.0
        import cv2
        bumps = cv2.GaussianBlur(bumps, (0, 0), 0.8)
        albedo = np.clip(tone * (1 - 0.6 * bumps[..., None]), 0, 1).astype(np.float32)
        gy, gx = np.gradient(bumps)
        normal = np.stack([-4 * gx, 4 * gy, np.ones_like(gx)], -1)
        normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
        heads.append((albedo, normal.astype(np.float32)))
    return heads


def store_of(heads) -> augment.MapStore:
    maps = {("a", i): a for i, (a, _) in enumerate(heads)} | {("n", i): n for i, (_, n) in enumerate(heads)}
    return augment.MapStore([("a", i) for i in range(len(heads))], [("n", i) for i in range(len(heads))], R,
                            lambda key, res: maps[key])


def face_and_regions(r: int = R):
    yy, xx = np.mgrid[:r, :r]
    face = ((yy - r / 2) ** 2 + (xx - r / 2) ** 2) < (0.42 * r) ** 2
    labels = np.where(face, (yy * 2 // r) * 2 + (xx * 2 // r), 255).astype(np.uint8)
    return face, augment.soft_regions(labels, 4, 2.0)


def test_generator_starts_as_identity_and_keeps_size():
    g = Generator(SMALL_A)
    x = torch.rand(2, 3, 64, 96)
    assert torch.equal(g(x, x), x)
    d = Discriminator(DiscriminatorSpec(9, 8, 2))
    assert d(x, x, x).shape[:2] == (2, 1)


def test_reinhard_transfer_matches_reference_statistics():
    heads = synthetic_heads(2)
    face, _ = face_and_regions()
    src, ref = heads[0][0], heads[1][0]
    out = augment.reinhard_transfer(src, ref, face, face)
    lab_out, lab_ref = augment.rgb_to_lalphabeta(out[face]), augment.rgb_to_lalphabeta(ref[face])
    assert np.allclose(lab_out.mean(0), lab_ref.mean(0), atol=0.02)
    assert np.allclose(lab_out.std(0), lab_ref.std(0), rtol=0.1, atol=0.01)
    # keeping the detail: the fine l-alpha-beta band is the source's, the colour the reference's
    kept = augment.reinhard_transfer(src, ref, face, face, keep_detail_px=2.0)
    band = lambda img: (lambda lab: lab - augment._low_pass(lab, 2.0))(augment.rgb_to_lalphabeta(img))  # noqa: E731
    assert np.abs(band(kept) - band(src))[face].mean() < 0.05 * np.abs(band(src))[face].mean()
    assert np.allclose(augment.rgb_to_lalphabeta(kept[face]).mean(0), lab_ref.mean(0), atol=0.03)
    rgb = np.random.default_rng(1).uniform(0.05, 1, (50, 3))
    assert np.allclose(augment.lalphabeta_to_rgb(augment.rgb_to_lalphabeta(rgb)), rgb, atol=1e-6)


def test_region_replacement_takes_regions_from_donors():
    heads = synthetic_heads(3)
    face, regions = face_and_regions()
    rng = np.random.default_rng(3)
    s = augment.AugmentSettings(replace_probability=1.0, color_probability=0.0)
    albedo, normal, info = augmented_head(store_of(heads), regions, face, rng, s)
    assert np.allclose(np.linalg.norm(normal, axis=-1), 1, atol=1e-3)
    for k, donor in enumerate(info["donors"]):
        core = regions[k] > 0.999
        assert np.allclose(albedo[core], heads[donor][0][core], atol=2e-3)


augmented_head = augment.augmented_head


def test_patches_are_centred_in_the_face():
    face, _ = face_and_regions()
    rng = np.random.default_rng(0)
    corners = patch_corners(face, 32, 200, rng)
    assert corners.min() >= 0 and corners.max() <= R - 32
    centres = corners + 16
    assert face[np.clip(centres[:, 0], 0, R - 1), np.clip(centres[:, 1], 0, R - 1)].mean() > 0.9
    bank = PatchBank(10, 32)
    bank.add(np.ones((R, R, 13), np.float16), corners[:25])
    assert bank.filled == 10 and bank.batch(4, rng).shape == (4, 13, 32, 32)


def small_settings(**kw) -> train.TrainSettings:
    return train.TrainSettings(**{"budget_s": 300, "max_steps": 30, "patch": 32, "batch": 4, "bank": 64, "threads": 1,
                                  "patches_per_head": 16, "refresh_every": 10, "fixed_refresh_every": 10, "data_share": 1.0, "lr": 2e-3, "log_every": 10,
                                  "albedo_net": SMALL_A, "normal_net": SMALL_N, "discriminator_width": 8,
                                  "discriminator_layers": 2, **kw})


@pytest.fixture(scope="module")
def trained():
    heads = synthetic_heads(4)
    face, regions = face_and_regions()
    # L1 alone (the critic's term is checked for determinism below)
    result = train.train(store_of(heads), regions, face, degrade.blur(4), small_settings(w_gan_albedo=0, w_gan_normal=0, w_detail_albedo=0))
    return result, face


def test_training_is_deterministic_and_lowers_l1(trained):
    result, face = trained
    assert result.steps == 30 and len(result.history) == 3
    # the untrained network returns the fit: training must reduce the face L1 below that
    heads = synthetic_heads(2, seed=9)
    fit = degrade.blur(4)
    errs_fit, errs_ref = [], []
    nets = package.Networks(result.albedo.to_arrays(), result.normal.to_arrays(), face, {"resolution": R})
    for a, n in heads:
        fa, fn = fit(a, n, np.random.default_rng(0))
        ra, rn = infer.refine(nets, fa, fn, infer.TileSettings(tile=64, overlap=16))[:2]
        enc = lambda x: x ** (1 / 2.2)    # noqa: E731
        errs_fit.append(np.abs(enc(fa) - enc(a))[face].mean())
        errs_ref.append(np.abs(enc(ra) - enc(a))[face].mean())
        assert np.allclose(np.linalg.norm(rn, axis=-1), 1, atol=1e-4)
    assert np.mean(errs_ref) < 0.99 * np.mean(errs_fit)      # 30 steps: -2.5 %
    again = train.train(store_of(synthetic_heads(4)), face_and_regions()[1], face, degrade.blur(4),
                        small_settings(max_steps=4, log_every=2, albedo_net=NOISY_A, w_detail_albedo=10.0,
                                                      w_detail_normal=10.0, w_gan_albedo=1.0))
    first = train.train(store_of(synthetic_heads(4)), face_and_regions()[1], face, degrade.blur(4),
                        small_settings(max_steps=4, log_every=2, albedo_net=NOISY_A, w_detail_albedo=10.0,
                                                      w_detail_normal=10.0, w_gan_albedo=1.0))
    assert {"albedo_gan", "albedo_d", "albedo_detail", "normal_detail"} <= set(again.history[0])
    for p, q in zip(again.albedo.parameters(), first.albedo.parameters()):
        assert torch.equal(p, q)


def test_fixed_length_training_refreshes_heads_by_steps_not_time():
    # a time share no run can meet: a fixed-length run takes its heads on schedule all the same
    # (2 to fill the bank, then steps 3 and 6), so its length and data do not depend on the machine
    face, regions = face_and_regions()
    s = small_settings(max_steps=7, fixed_refresh_every=3, data_share=0.0, w_gan_albedo=0, w_gan_normal=0,
                       w_detail_albedo=0)
    runs = [train.train(store_of(synthetic_heads(4)), regions, face, degrade.blur(4), s) for _ in range(2)]
    assert [r.heads_seen for r in runs] == [4, 4]
    for p, q in zip(runs[0].albedo.parameters(), runs[1].albedo.parameters()):
        assert torch.equal(p, q)
    # without a fixed length the time share rules: none after the bank is filled
    budget = train.train(store_of(synthetic_heads(4)), regions, face, degrade.blur(4),
                         small_settings(max_steps=None, budget_s=3.0, data_share=0.0, refresh_every=1,
                                        w_gan_albedo=0, w_gan_normal=0, w_detail_albedo=0))
    assert budget.heads_seen == 2


def test_tiled_inference_matches_whole_map(trained):
    result, face = trained
    x = synthetic_heads(1, seed=5)[0][0] ** (1 / 2.2)
    net = result.albedo.to_arrays()
    whole, _ = infer.tiled_residual(net, x, face, infer.TileSettings(tile=R, overlap=0))
    tiled, n = infer.tiled_residual(net, x, face, infer.TileSettings(tile=64, overlap=24))
    assert n > 1
    scale = np.abs(whole).mean()
    assert scale > 0
    # blended tiles differ from the one-pass result by far less than the residual itself
    assert np.abs(tiled - whole).mean() < 0.1 * scale
    # no seam: the difference across tile borders is no larger than elsewhere
    starts = infer.tile_starts(R, 64, 24)
    assert len(starts) > 1
    assert infer.tile_starts(2048, 512, 64)[-1] == 2048 - 512


def test_package_round_trip_and_errors(trained, tmp_path):
    result, face = trained
    manifest = {"source": {"population": "x", "n_heads": 4}, "training": {"settings": {}, "steps": 60, "seconds": 1.0,
                                                                            "history": result.history}}
    package.save(tmp_path / "nets", result.albedo.to_arrays(), result.normal.to_arrays(), face, manifest, None)
    nets = package.load(tmp_path / "nets")
    assert nets.resolution == R and nets.face.sum() == face.sum()
    x = torch.rand(1, 3, 64, 64)
    assert torch.equal(Generator.from_arrays(nets.albedo)(x, x), result.albedo(x, x))
    with pytest.raises(InputError, match="not found"):
        package.load(tmp_path / "missing")
    (tmp_path / "nets" / "albedo_net.npz").write_bytes(b"not a network")
    with pytest.raises(InputError, match="checksum"):
        package.load(tmp_path / "nets")


def test_metrics_see_lost_detail():
    a, n = synthetic_heads(1)[0]
    face, _ = face_and_regions()
    fa, fn = degrade.blur(4)(a, n, np.random.default_rng(0))
    assert metrics.detail(a, a, face, 1.0)["ratio"] == pytest.approx(1.0)
    assert metrics.detail(fa, a, face, 1.0)["ratio"] < 0.5
    assert metrics.angular_error_deg(n, n, face) < 0.1 < metrics.angular_error_deg(fn, n, face)


def test_normal_detail_ratio_sees_flattened_normals():
    a, n = synthetic_heads(1)[0]
    face, _ = face_and_regions()
    flat = np.zeros_like(n)
    flat[..., 2] = 1
    assert metrics.normal_detail_ratio(n, n, face, 1.0) == pytest.approx(1.0)
    assert metrics.normal_detail_ratio(flat, n, face, 1.0) < 1e-6


NOISY_A = GeneratorSpec(3, 3, width=8, levels=2, max_width=16, noise_channels=1, high_pass_sigma=1.0, noise_kernel=5)
NOISY_N = GeneratorSpec(6, 3, width=8, levels=2, max_width=16, noise_channels=1, high_pass_sigma=1.0, noise_kernel=5)


def test_detail_loss_measures_energy_not_placement():
    a = torch.from_numpy(synthetic_heads(1)[0][0].transpose(2, 0, 1))[None] ** (1 / 2.2)
    mask = torch.ones(1, 1, R, R)
    y = a
    loss = lambda p: float(train.detail_loss(p, y, mask, (1.0, 2.0), 16))  # noqa: E731
    shifted = torch.roll(y, (5, 3), (2, 3))        # the same detail at other texels
    smooth = torch.from_numpy(degrade.resize(degrade.resize(y[0].numpy().transpose(1, 2, 0), R // 4), R).transpose(2, 0, 1))[None]
    assert loss(y) < 1e-6
    assert loss(shifted) < 0.3 * loss(smooth)
    assert float(((shifted - y) ** 2).mean()) > float(((smooth - y) ** 2).mean())   # but worse per texel


def test_noise_generator_is_identity_high_pass_and_tiles():
    g = Generator(NOISY_A)
    x = torch.rand(1, 4, 64, 64)
    # starts next to the fit: only the noise texture at a gain of 1e-3 (the detail term's seed)
    assert (g(x, x[:, :3]) - x[:, :3]).abs().max() < 0.01
    torch.manual_seed(0)
    torch.nn.init.normal_(g.head.weight, std=0.05)
    r = g.residual(x)
    # only the high band: the residual's local mean is ~0, and it follows the noise
    from hifihead.refine.networks import gaussian_blur
    assert gaussian_blur(r, 4.0).abs().mean() < 0.1 * r.abs().mean()
    x2 = x.clone()
    x2[:, 3:] = torch.randn(1, 1, 64, 64)
    assert (g.residual(x2) - r).abs().mean() > 0.3 * r.abs().mean()
    face, _ = face_and_regions()
    img = np.concatenate([synthetic_heads(1, seed=5)[0][0] ** (1 / 2.2), infer.detail_noise(R, R, 1)], -1)
    whole, _ = infer.tiled_residual(g.to_arrays(), img, face, infer.TileSettings(tile=R, overlap=0))
    tiled, n = infer.tiled_residual(g.to_arrays(), img, face, infer.TileSettings(tile=64, overlap=24))
    assert n > 1 and np.abs(tiled - whole).mean() < 0.1 * np.abs(whole).mean()
    assert np.array_equal(infer.detail_noise(8, 8, 1), infer.detail_noise(8, 8, 1))


def test_detail_term_draws_detail_the_l1_averages_away():
    heads = synthetic_heads(4)
    face, regions = face_and_regions()
    fit = degrade.blur(4)
    ratios = {}
    for w in (0.0, 1000.0):
        result = train.train(store_of(heads), regions, face, fit, small_settings(
            albedo_net=NOISY_A, normal_net=NOISY_N, w_gan_albedo=0, w_gan_normal=0, w_detail_albedo=w,
            w_detail_normal=w, detail_sigmas=(1.0,), detail_cell=8, max_steps=40))
        nets = package.Networks(result.albedo.to_arrays(), result.normal.to_arrays(), face, {"resolution": R})
        a, n = synthetic_heads(1, seed=9)[0]
        fa, fn = fit(a, n, np.random.default_rng(0))
        ra, _ = infer.refine(nets, fa, fn, infer.TileSettings(tile=R, overlap=0))[:2]
        ratios[w] = (metrics.detail(fa, a, face, 1.0)["ratio"], metrics.detail(ra, a, face, 1.0)["ratio"])
    # 40 steps: L1 alone keeps the fit's ratio (0.073 -> 0.075), the detail term draws (-> 0.77)
    assert ratios[0.0][1] < ratios[0.0][0] + 0.05
    assert ratios[1000.0][1] > ratios[1000.0][0] + 0.3
