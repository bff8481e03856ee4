"""optimize's geometry-first schedule (issue 14) and the pieces it is built from: the small
Adam, the appearance solve on a fixed geometry, and surface_fit's sparse normal equations."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from hifihead.fitting import appearance as A
from hifihead.fitting import surface_fit as SF
from hifihead.fitting.adam import Adam

from test_optimize import _run, _settings, face_error_mm, make_scene


def test_adam_matches_torch_adam_with_step_decay():
    torch.manual_seed(0)
    x0, y0 = torch.randn(5), torch.randn(3)

    def run(ours: bool):
        x, y = x0.clone().requires_grad_(), y0.clone().requires_grad_()
        groups = [{"params": [x], "lr": 0.05}, {"params": [y], "lr": 0.02}]
        if ours:
            opt, sched = Adam(groups, gamma=0.9, decay_every=10), None
        else:
            opt = torch.optim.Adam(groups)
            sched = torch.optim.lr_scheduler.StepLR(opt, step_size=10, gamma=0.9)
        for _ in range(35):
            opt.zero_grad()
            ((x ** 4).sum() + (y.sin() * x[:3]).sum()).backward()
            opt.step()
            if sched is not None:
                sched.step()
        return torch.cat([x.detach(), y.detach()])

    assert torch.allclose(run(True), run(False), atol=1e-7)


def _pixels(seed=0, m=3000, k=4, views=2):
    """Random pixels of a fixed geometry with known albedo coefficients and light."""
    g = torch.Generator().manual_seed(seed)
    n = torch.nn.functional.normalize(torch.randn(m, 3, generator=g) + torch.tensor([0.0, 0.0, -2.0]), dim=1)
    from hifihead.render import deferred as D
    basis9 = D.sh_basis(n)
    counts = [m // views] * (views - 1) + [m - (views - 1) * (m // views)]
    mean = 0.4 + 0.2 * torch.rand(m, 3, generator=g)
    modes = 0.05 * torch.randn(m, 3, k, generator=g)
    a_true = torch.tensor([1.0, -0.5, 0.3, 0.8])[:k]
    sh_true = D.ambient_sh(views, level=0.9)
    sh_true[:, 1, :] = -0.2
    sh_true[:, 2, :] = torch.tensor([-0.3, -0.25, -0.2])
    obs = A.colour(mean, modes, a_true, basis9, sh_true, counts)
    return mean, modes, a_true, basis9, sh_true, counts, obs


def test_appearance_solve_recovers_albedo_and_light_and_descends():
    mean, modes, a_true, basis9, sh_true, counts, obs = _pixels()
    obs = obs.clone()
    obs[:40] += 0.5                                     # a few outliers: l2,1 shrugs them off
    w = torch.ones(len(obs))
    a0, sh0 = torch.zeros(len(a_true)), torch.zeros_like(sh_true)
    sh0[:, 0] = 1.0
    a, sh, hist = A.solve(mean, modes, a0, basis9, sh0, counts, obs, w, w_rgb=20.0, w_alb=1e-6, iterations=8)
    assert all(h1 <= h0 + 1e-6 for h0, h1 in zip(hist, hist[1:])), hist
    assert torch.allclose(a, a_true, atol=0.05), (a, a_true)
    assert torch.allclose(sh, sh_true, atol=0.02)
    # a fixed albedo (no modes): the light alone
    _, sh2, _ = A.solve(mean, None, torch.zeros(0), basis9, sh0, counts,
                        A.colour(mean, None, torch.zeros(0), basis9, sh_true, counts), w, 20.0, 0.0, iterations=3)
    assert torch.allclose(sh2, sh_true, atol=1e-3)


def test_sparse_normal_equations_match_the_dense_jacobian():
    rng = np.random.default_rng(0)
    n, k, m, p = 40, 6, 500, 9
    Bf = rng.normal(size=(3 * n, k))
    corners, bary, normals = rng.integers(0, n, (m, 3)), rng.dirichlet([1, 1, 1], m), rng.normal(size=(m, 3))
    P, w, r = rng.normal(size=(m, p)), rng.random(m), rng.normal(size=m)
    S = SF._normal_rows(corners, bary, normals, n)
    J = np.hstack([S.toarray() @ Bf, P])
    dense = sum(bary[:, j:j + 1] * np.einsum("md,mdk->mk", normals, Bf.reshape(n, 3, k)[corners[:, j]]) for j in range(3))
    assert np.allclose(J[:, :k], dense)
    A_, b_ = np.zeros((k + p, k + p)), np.zeros(k + p)
    SF._accumulate(A_, b_, Bf, [(S, P, w, r)])
    assert np.allclose(A_, J.T @ (J * w[:, None])) and np.allclose(b_, J.T @ (w * r))
    # two pair sets sharing the basis products: the sum of their normal equations
    A2, b2 = np.zeros_like(A_), np.zeros_like(b_)
    SF._accumulate(A2, b2, Bf, [(S[:200], P[:200], w[:200], r[:200]), (S[200:], P[200:], w[200:], r[200:])])
    assert np.allclose(A2, A_) and np.allclose(b2, b_)


def test_the_stop_tests_prediction_is_the_linearised_residual():
    rng = np.random.default_rng(1)
    n, k, m, p = 30, 5, 300, 6
    Bf = rng.normal(size=(3 * n, k))
    S = SF._normal_rows(rng.integers(0, n, (m, 3)), rng.dirichlet([1, 1, 1], m), rng.normal(size=(m, 3)), n)
    P, r, d = rng.normal(size=(m, p)), rng.normal(size=m), rng.normal(size=k + p)
    J = np.hstack([S.toarray() @ Bf, P])
    assert np.isclose(SF._predicted_mm(S, P, Bf, d, r), 1e3 * np.abs(r - J @ d).mean())
    # the least-squares step of exact residuals predicts their end: 0
    d_exact = rng.normal(size=k + p)
    assert SF._predicted_mm(S, P, Bf, d_exact, J @ d_exact) < 1e-9


@pytest.fixture(scope="module")
def misaligned(ict_model, tmp_path_factory):
    """The optimize scene, whose fit-init poses are each perturbed by 1 deg / 2 mm."""
    root = tmp_path_factory.mktemp("misaligned")
    c_true, poses = make_scene(ict_model, root, seed=5)
    return root, c_true, poses


def test_geometry_worker_gives_the_single_process_result(ict_model, ict_model_dir, misaligned, tmp_path):
    """The geometry in a second process (the stage's default) is the same computation: the
    same coefficients, poses, offsets and files, byte for byte; a worker whose run fails
    passes the failure on as one error."""
    from hifihead.errors import InputError
    from hifihead.fitting import geometry_worker as GW
    from hifihead.fitting import optimize as O

    root, *_ = misaligned
    s = _settings(iterations=20)
    one = O.run(root / "views", root / "init", tmp_path / "one", ict_model_dir, None, s)
    worker = GW.GeometryWorker(ict_model_dir, s)
    two = O.run(root / "views", root / "init", tmp_path / "two", ict_model_dir, None, s, worker=worker)
    assert not worker._proc.is_alive()
    for key in ("shape", "views_used", "refine", "final_losses"):
        assert one[key] == two[key], key
    for name in ("mesh.ply", "mesh_front.ply", "identity_offset.npy", "albedo.exr"):
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes(), name
    idle = GW.GeometryWorker(ict_model_dir, s)
    with pytest.raises(InputError, match="views.json"):
        O.run(tmp_path / "nowhere", root / "init", tmp_path / "three", ict_model_dir, None, s, worker=idle)
    assert not (tmp_path / "three").exists()
    assert idle._proc.exitcode == 0       # it saw the pipe close and ended (not terminated after a wait)


def test_bad_input_found_by_the_geometry_process_is_the_stages_error(ict_model_dir, misaligned, tmp_path,
                                                                      monkeypatch):
    """An InputError raised in the geometry process reaches the stage as that error (its path
    and problem), and nothing is written."""
    from hifihead.errors import InputError
    from hifihead.fitting import geometry_worker as GW
    from hifihead.fitting import optimize as O

    def broken(*args, **kwargs):
        raise InputError(tmp_path / "views" / "up" / "depth.exr", "EXR pixel data is truncated or corrupt")

    root, *_ = misaligned
    s = _settings(iterations=20)
    monkeypatch.setattr(GW, "make_refine", broken)      # the forked process runs the patched module
    worker = GW.GeometryWorker(ict_model_dir, s)
    monkeypatch.undo()                                  # the stage's own make_refine is the real one
    with pytest.raises(InputError) as e:
        O.run(root / "views", root / "init", tmp_path / "out", ict_model_dir, None, s, worker=worker)
    assert e.value.path == tmp_path / "views" / "up" / "depth.exr"
    assert e.value.problem == "EXR pixel data is truncated or corrupt"
    assert not (tmp_path / "out").exists() and not worker._proc.is_alive()


def test_geometry_first_aligns_every_view_and_fits_the_face(ict_model, ict_model_dir, misaligned, tmp_path):
    """From fit-init's independently perturbed poses, the default schedule puts every view's
    face within half a millimetre (the joint Adam loop of as many steps as the polish does
    not), and reports the same loss terms, in a history that starts at fit-init."""
    root, c_true, poses = misaligned
    doc = _run(ict_model, ict_model_dir, root, tmp_path / "gf", iterations=20)
    joint = _run(ict_model, ict_model_dir, root, tmp_path / "joint", iterations=20, geometry_first={"enabled": False})

    def errs(d):
        return [face_error_mm(ict_model, np.asarray(d["shape"]["identity"]), np.asarray(v["model_to_camera"]).reshape(4, 4),
                              c_true, poses[v["group"]]) for v in d["views_used"]]
    assert max(errs(doc)) < 0.5 and max(errs(doc)) < 0.5 * max(errs(joint)), (errs(doc), errs(joint))   # 0.21 vs 0.76 mm
    assert [m["deg"] > 0.3 for m in doc["refine"]["view_corrections"]] == [True, True]
    hist = json.loads((tmp_path / "gf" / "losses.json").read_text())["history"]
    assert len(hist["total"]) == doc["settings"]["geometry_first"]["iterations"] + 3
    assert hist["total"][-1] < 0.5 * hist["total"][0] and hist["rgb"][1] < hist["rgb"][0]
    assert set(doc["final_losses"]) == set(joint["final_losses"])
    assert doc["final_losses"]["rgb"] < 0.85 * joint["final_losses"]["rgb"]     # achieved 0.012 vs 0.029
