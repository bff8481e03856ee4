"""Shared test fixtures: the shared data folder and a CLI runner."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from click.testing import CliRunner

from hifihead.cli import cli

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("HIFIHEAD_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session", autouse=True)
def _network_cache(tmp_path_factory):
    """Converted identity networks are cached in a session folder, not the user's home."""
    if "HIFIHEAD_CACHE" not in os.environ:
        os.environ["HIFIHEAD_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    yield


def view_landmarks(p3, depth, K) -> dict:
    """views.json landmark entries of MediaPipe points p3 (478, 3) in a camera with intrinsics
    K: 2D projections, and 3D points where the depth map sees them (within 5 mm), else None;
    the Multi-PIE 68 subset through the landmark table."""
    import numpy as np
    from hifihead.fitting import landmarks as L

    p2 = K.project(p3)
    ix = np.clip(np.rint(p2).astype(int), 0, [K.width - 1, K.height - 1])
    d = depth[ix[:, 1], ix[:, 0]]
    seen = (d > 0) & (np.abs(d - p3[:, 2]) < 0.005)
    pts3 = [q.tolist() if s else None for q, s in zip(p3, seen)]
    pts2 = [q.tolist() for q in p2]
    sel = L.mediapipe_table()["to_multipie68"]
    return {"landmarks": {"scheme": "mediapipe478", "points2d": pts2, "points3d": pts3},
            "multipie68": {"points2d": [pts2[j] for j in sel], "points3d": [pts3[j] for j in sel]}}


def missing_input(reason: str) -> None:
    """A test input is absent: under CI (``CI=true``) that is a failure, elsewhere a skip, so a
    machine without the shared data still runs the rest but CI cannot pass by skipping."""
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        pytest.fail(f"required test input missing under CI: {reason}", pytrace=False)
    pytest.skip(reason)


def shared(*parts: str) -> Path:
    """A file under ../shared/data (or $HIFIHEAD_SHARED_DATA); skips the test when it is absent
    (fails under CI)."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        missing_input(f"shared data not found: {p}")
    return p


def ict_source() -> Path:
    """ICT-FaceKit as setup finds it: $HIFIHEAD_ICT_FACEKIT, the shared data folder, or the
    archive ``./run.sh setup`` downloads into data/downloads."""
    from hifihead.errors import InputError
    from hifihead.model import ict

    try:
        return ict.locate_source(REPO)
    except InputError as e:
        missing_input(str(e))


@pytest.fixture(scope="session")
def ict_model_dir(tmp_path_factory) -> Path:
    """The ICT model package, imported once per test session from the shared tarball."""
    from hifihead.model import ict

    out = tmp_path_factory.mktemp("models") / "ict"
    ict.import_ict(ict_source(), out)
    return out


@pytest.fixture(scope="session")
def ict_model(ict_model_dir):
    """The imported ICT model, loaded (bases memory-mapped)."""
    from hifihead.model import package

    return package.load(ict_model_dir)


@pytest.fixture
def run_cli():
    """Run ``hifihead ARGS...`` in-process; returns click's Result (exit_code, output, stderr)."""
    runner = CliRunner()

    def run(*args: str):
        return runner.invoke(cli, [str(a) for a in args], catch_exceptions=False)

    return run
