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


def test_demo_fits_the_small_basis_other_captures_the_full_one(tmp_path):
    """The demo capture names the small build (captures.demo.model = build_3dmm.demo.combined),
    which the *_demo rules make at build_3dmm.demo's sizes; a capture without a model fits
    optimize.model, and the full-size build is not planned for the demo."""
    small = tmp_path / "combined-demo"
    cfg = tmp_path / "over.yaml"
    cfg.write_text(
        f"results: {tmp_path / 'results'}\n"
        f"build_3dmm: {{demo: {{population: {tmp_path / 'pop'}, n_heads: 100, n_generated: 10000, "
        f"out: {tmp_path / 'augmented-demo'}, combined: {small}}}}}\n"
        f"captures: {{demo: {{model: {small}}}, other: {{source: data/demo/demo.r3d}}}}\n")
    demo_only = _snakemake("-n", "-p", "--configfile", "config.yaml", str(cfg), "--",
                           str(tmp_path / "results" / "demo" / "fit-init"))
    out = demo_only.stdout + demo_only.stderr
    assert demo_only.returncode == 0, out[-4000:]
    for rule in ("population_shard_demo", "population_index_demo", "build_3dmm_demo", "combine_basis_demo"):
        assert f"rule {rule}:" in out, out[-4000:]
    assert "rule build_3dmm:" not in out and "rule combine_basis:" not in out, out[-4000:]
    assert "--n 100 " in out and "--n-generated 10000 " in out and f"--out {tmp_path / 'pop'} " in out
    assert f"--model {small} " in out

    other = _snakemake("-n", "-p", "--configfile", "config.yaml", str(cfg), "--",
                       str(tmp_path / "results" / "other" / "fit-init"))
    out = other.stdout + other.stderr
    assert other.returncode == 0, out[-4000:]
    fit = [line for line in out.splitlines() if "hifihead fit-init" in line]
    assert len(fit) == 1 and "--model models/combined " in fit[0], fit
