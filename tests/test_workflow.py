"""The Snakemake workflow itself: it parses, its DAG resolves, and Snakemake's linter is clean."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _snakemake(*args: str) -> subprocess.CompletedProcess:
    exe = shutil.which("snakemake", path=str(Path(sys.executable).parent)) or shutil.which("snakemake")
    if exe is None:
        pytest.fail("snakemake is not installed in the environment")
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    return subprocess.run([exe, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)


def test_snakemake_lint_is_clean():
    r = _snakemake("--lint")
    out = r.stdout + r.stderr
    assert "Lints for" not in out, out[-4000:]
    assert r.returncode == 0, out[-4000:]


def test_dry_run_plans_the_demo(tmp_path):
    """A dry run in an empty results folder plans every stage of the demo capture."""
    r = _snakemake("-n", "--quiet", "rules", "--config", f"results={tmp_path / 'results'}")
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-4000:]
    for rule in ("ingest", "select_frames", "fit_init", "optimize"):
        assert rule in out, out[-4000:]
