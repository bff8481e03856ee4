"""Identity features: SFace in torch vs OpenCV's runtime, gradients, identity discrimination on
synthetic heads, five-point alignment on a real iPhone portrait."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from conftest import shared
from hifihead.identity import align, cosine, load_network
from hifihead.identity.network import sface_path


@pytest.fixture(scope="module")
def net():
    return load_network("sface")


@pytest.fixture(scope="module")
def opencv_sface(tmp_path_factory):
    """OpenCV's FaceRecognizerSF on the same file. OpenCV 5.1 refuses the file as shipped
    (the quantiser left the float weights declared as unused graph inputs), so it gets a
    copy whose only graph input is the image; nodes and weights are untouched."""
    import onnx

    m = onnx.load(str(sface_path()))
    keep = [i for i in m.graph.input if i.name == "data"]
    del m.graph.input[:]
    m.graph.input.extend(keep)
    path = tmp_path_factory.mktemp("sface") / "sface.onnx"
    onnx.save(m, str(path))
    return cv2.FaceRecognizerSF.create(str(path), "")


@pytest.fixture(scope="module")
def portrait():
    """The real frontal iPhone selfie (RGB uint8) and its MediaPipe 478 landmarks."""
    import pillow_heif

    from hifihead.frames.landmarks import MediaPipeFaceMesh

    img = np.ascontiguousarray(np.asarray(pillow_heif.open_heif(shared("iphone-portrait-depth", "heic_face_data.heic")))[..., :3])
    det = MediaPipeFaceMesh()
    lm = det.detect(img)
    det.close()
    assert lm is not None
    return img, lm.points


def _rot_y(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _render(head, model_to_cam: np.ndarray, light, K):
    """A Lambert + ambient render (H, W, 3) float sRGB of a SimHead and its five ArcFace points
    (5, 2) from the projected 68 landmarks."""
    from hifihead.color import srgb_encode
    from hifihead.render.raycast import interpolate, raycast
    from hifihead.synth.simulator import head_albedo

    R, t = model_to_cam[:3, :3], model_to_cam[:3, 3]
    v = head.vertices @ R.T + t
    pix, tri, bary = raycast(v, head.triangles, K).hits()
    f = head.triangles
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    np.add.at(vn, f.ravel(), np.repeat(n, 3, axis=0))
    vn /= np.linalg.norm(vn, axis=1, keepdims=True) + 1e-12
    nn = interpolate(tri, bary, vn[f])
    nn /= np.linalg.norm(nn, axis=1, keepdims=True) + 1e-12
    light = np.asarray(light, np.float64) / np.linalg.norm(light)
    img = np.full((K.height * K.width, 3), 0.3, np.float32)
    img[pix] = head_albedo(head, tri, bary) * (0.35 + 0.75 * np.clip(nn @ light, 0, None))[:, None]
    img = srgb_encode(np.clip(img, 0, 1)).reshape(K.height, K.width, 3).astype(np.float32)
    p = head.landmarks68 @ R.T + t
    uv = np.stack([K.fx * p[:, 0] / p[:, 2] + K.cx, K.fy * p[:, 1] / p[:, 2] + K.cy], axis=1)
    return img, np.stack([uv[36:42].mean(0), uv[42:48].mean(0), uv[30], uv[48], uv[54]])


@pytest.fixture(scope="module")
def synthetic_crops(ict_model, ict_model_dir, tmp_path_factory):
    """Aligned 112x112 crops (6, 3, 112, 112) in [0, 1]: three population heads, two views
    each (yaw -15 / +15 deg, different light); rows 2i and 2i+1 are the same head."""
    from hifihead.capture.camera import Intrinsics
    from hifihead.synth import population, scene

    out = tmp_path_factory.mktemp("idpop")
    population.generate(ict_model_dir, out, n=3, seed=3, resolution=128)
    K = Intrinsics(fx=600.0, fy=600.0, cx=127.5, cy=127.5, width=256, height=256)
    crops = []
    for i in range(3):
        head = scene.head_from_subject(out / "subjects" / f"{i:04d}", ict_model)
        centre = head.landmarks68.mean(0)
        for yaw, light in ((-15.0, (0.3, -0.4, -1.0)), (15.0, (-0.5, -0.2, -1.0))):
            T = np.eye(4)
            T[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ _rot_y(yaw)   # model (y up, z out) -> OpenCV camera
            T[:3, 3] = -T[:3, :3] @ centre + [0.0, 0.0, 0.42]
            img, p5 = _render(head, T, light, K)
            M = align.alignment_matrix(p5)
            crops.append(align.warp(torch.from_numpy(img).permute(2, 0, 1)[None], M[None]))
    return torch.cat(crops)


def test_network_interface(net):
    assert net.input_size == 112 and net.dim == 128
    with pytest.raises(ValueError):
        net.embed(torch.zeros(1, 3, 100, 100))
    with pytest.raises(KeyError):
        load_network("no-such-network")


def test_matches_opencv_runtime(net, opencv_sface, synthetic_crops, portrait):
    img, pts = portrait
    real = cv2.warpAffine(img, align.alignment_matrix(align.five_points(pts)), (112, 112))
    crops = np.concatenate([np.round(synthetic_crops.permute(0, 2, 3, 1).numpy() * 255).astype(np.uint8), real[None]])
    ref = np.stack([opencv_sface.feature(np.ascontiguousarray(c[..., ::-1])).ravel() for c in crops])  # OpenCV wants BGR
    with torch.no_grad():
        ours = net.embed(torch.from_numpy(crops).permute(0, 3, 1, 2).float() / 255.0)
    cos = cosine(ours, torch.from_numpy(ref / np.linalg.norm(ref, axis=1, keepdims=True)).float())
    assert torch.all(cos > 0.99), cos
    assert torch.allclose(ours.norm(dim=1), torch.ones(len(crops)), atol=1e-5)


def test_gradient_reaches_the_input_image(net, synthetic_crops):
    img = torch.nn.functional.interpolate(synthetic_crops[:1], size=(200, 200), mode="bilinear")
    img = img.clone().requires_grad_(True)
    M = align.alignment_matrix(align.template(112) * (200 / 112))   # crop = the whole image
    loss = 1.0 - cosine(net.embed(align.warp(img, M[None])), net.embed(synthetic_crops[2:3]).detach()).sum()
    loss.backward()
    g = img.grad
    assert torch.isfinite(g).all() and g.abs().max() > 0
    # first-order check along the gradient
    eps = 1e-3
    with torch.no_grad():
        d = g / g.norm()
        up = 1.0 - cosine(net.embed(align.warp(img + eps * d, M[None])), net.embed(synthetic_crops[2:3])).sum()
        dn = 1.0 - cosine(net.embed(align.warp(img - eps * d, M[None])), net.embed(synthetic_crops[2:3])).sum()
    assert abs(float((up - dn) / (2 * eps)) - float(g.norm())) < 0.1 * float(g.norm())


def test_same_head_scores_higher_than_different_heads(net, synthetic_crops):
    with torch.no_grad():
        e = net.embed(synthetic_crops)
    sim = (e @ e.T).numpy()
    same = np.array([sim[2 * i, 2 * i + 1] for i in range(3)])
    diff = np.array([sim[a, b] for a in range(6) for b in range(6) if a // 2 < b // 2])
    assert same.min() > diff.max(), (same, diff)


def test_alignment_matrix_recovers_a_similarity():
    rng = np.random.default_rng(0)
    ang, s, t = 0.3, 2.5, np.array([300.0, 410.0])
    A = s * np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    pts = (align.TEMPLATE_112 - t) @ np.linalg.inv(A).T       # image points that map exactly
    M = align.alignment_matrix(pts)
    np.testing.assert_allclose(M[:, :2] @ pts.T + M[:, 2:], align.TEMPLATE_112.T, atol=1e-9)
    pts[2] = np.nan                                          # a missing point is ignored
    np.testing.assert_allclose(align.alignment_matrix(pts), M, atol=1e-9)
    # torch warp agrees with cv2.warpAffine
    img = rng.uniform(0, 255, (160, 140, 3)).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), 2.0)
    M2 = align.alignment_matrix(align.template() * 1.1 + [5.0, 9.0])
    ref = cv2.warpAffine(img, M2, (112, 112))
    ours = align.warp(torch.from_numpy(img).permute(2, 0, 1)[None], M2[None])[0].permute(1, 2, 0).numpy()
    assert np.abs(ours - ref)[2:-2, 2:-2].max() < 0.05


def test_five_points_on_a_real_portrait(portrait):
    img, pts = portrait
    p5 = align.five_points(pts)
    assert p5[0, 0] < p5[1, 0] and p5[3, 0] < p5[4, 0]      # subject's right eye / mouth corner is image left
    assert p5[0, 1] < p5[2, 1] < p5[3, 1]                    # eyes above nose above mouth
    M = align.alignment_matrix(p5)
    on_crop = p5 @ M[:, :2].T + M[:, 2]
    eye_err = np.linalg.norm(on_crop[:2] - align.TEMPLATE_112[:2], axis=1)
    assert eye_err.max() < 2.5, eye_err                      # least squares over 5 points: not exact
    assert np.linalg.norm(on_crop[:2].mean(0) - align.TEMPLATE_112[:2].mean(0)) < 1.0
    # the eyes really are there in the crop: MediaPipe run again on the (upscaled) crop finds
    # the irises where the mapped points say
    from hifihead.frames.landmarks import MediaPipeFaceMesh

    crop = cv2.resize(cv2.warpAffine(img, M, (112, 112)), (448, 448), interpolation=cv2.INTER_CUBIC)
    det = MediaPipeFaceMesh()
    again = det.detect(crop)
    det.close()
    assert again is not None
    eyes = (again.points[[468, 473]] + 0.5) / 4.0 - 0.5
    assert np.linalg.norm(eyes - on_crop[:2], axis=1).max() < 1.5
    assert np.linalg.norm(eyes - align.TEMPLATE_112[:2], axis=1).max() < 3.0
    # iris missing: the eye corners stand in
    pts2 = pts.copy()
    pts2[468] = np.nan
    assert np.linalg.norm(align.five_points(pts2)[0] - p5[0]) < 0.15 * np.linalg.norm(p5[1] - p5[0])


def test_blocked_dequantize_matches_the_onnx_definition():
    from hifihead.identity.onnx_torch import dequantize_linear

    rng = np.random.default_rng(1)
    for shape, axis, block in [((6, 70), 1, 16), ((9, 4), 0, 4), ((3, 9), 1, 9)]:
        x = rng.integers(-128, 128, shape).astype(np.int8)
        sshape = list(shape)
        sshape[axis] = -(-shape[axis] // block)        # ceil: the last block may be short
        s = rng.uniform(0.01, 0.1, sshape).astype(np.float32)
        z = rng.integers(-5, 6, sshape).astype(np.int8)
        idx = np.arange(shape[axis]) // block          # element i uses scale i // block along axis
        ref = (x.astype(np.float32) - np.take(z, idx, axis=axis)) * np.take(s, idx, axis=axis)
        np.testing.assert_array_equal(dequantize_linear(x, s, z, axis, block), ref)


def test_converted_network_cache_round_trips_and_heals(tmp_path):
    """load_cached writes the folded graph once; a later load reads it (same outputs, no ONNX
    parsing) and a corrupt cache file is rebuilt instead of failing."""
    from hifihead.identity.onnx_torch import OnnxModule, load_cached
    x = torch.rand(2, 3, 112, 112, generator=torch.Generator().manual_seed(0)) * 255
    ref = OnnxModule(sface_path()).eval()(x)
    first = load_cached(sface_path(), tmp_path).eval()
    files = list(tmp_path.glob("*.pt"))
    assert len(files) == 1 and not list(tmp_path.glob("*.tmp"))
    second = load_cached(sface_path(), tmp_path).eval()
    assert torch.allclose(first(x), ref) and torch.allclose(second(x), ref)
    files[0].write_bytes(b"not a torch file")
    healed = load_cached(sface_path(), tmp_path).eval()
    assert torch.allclose(healed(x), ref)
    assert files[0].stat().st_size > 1_000_000
