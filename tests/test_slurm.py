"""Cluster runs: the rules' CLI command, and profiles/slurm against a real scheduler.

The SLURM test brings up a throw-away single-node SLURM (scripts/slurm_single_node.sh: munged,
slurmctld, slurmd, no accounting), runs a small build_3dmm through `--profile profiles/slurm`
with no virtual environment on PATH, checks that its jobs went through SLURM with the
resources the rules declare, and that its outputs equal a local `--cores 2` run's. It needs
the executor plugins of requirements-cluster.txt (`./run.sh test` installs them) and SLURM
(installed from Debian's packages when root); without them it is skipped, except under
CI=true, where it fails.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import REPO, shared
from hifihead.artefacts import read_exr

IN_CI = os.environ.get("CI") == "true"
SCRIPT = REPO / "scripts" / "slurm_single_node.sh"
PARTITION = "hifihead-test"
# PATH of a shell with nothing activated: rules must find the CLI without the venv on it
BARE_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
SMALL = {"n_heads": 4, "shard_size": 2, "seed": 0, "resolution": 128, "n_generated": 400}


def unavailable(reason: str):
    """Skips the test, or fails it under CI, where the cluster test must run."""
    if IN_CI:
        pytest.fail(f"{reason} (CI=true: the cluster test must run)")
    pytest.skip(reason)


def snakemake(workdir: Path, *args: str, limit_s: int, env: dict | None = None) -> subprocess.CompletedProcess:
    """Runs the workflow in workdir (a copy of config.yaml there) with a bare PATH, bounded by
    SIGINT after limit_s (Snakemake then cancels its cluster jobs)."""
    cmd = ["timeout", "-s", "INT", "-k", "30", str(limit_s), sys.executable, "-m", "snakemake",
           "-s", str(REPO / "Snakefile"), *args]
    run_env = {**os.environ, "PATH": BARE_PATH, **(env or {})}
    return subprocess.run(cmd, cwd=workdir, env=run_env, capture_output=True, text=True,
                          timeout=limit_s + 60)


def workdir_with(tmp: Path, name: str, build_3dmm: dict, model: dict) -> tuple[Path, Path]:
    """A run folder with config.yaml and a config file for a small build_3dmm into tmp/name."""
    work = tmp / name / "work"
    work.mkdir(parents=True)
    shutil.copy(REPO / "config.yaml", work / "config.yaml")
    cfg = work / "small.yaml"
    out = tmp / name
    cfg.write_text(yaml.safe_dump({
        "model": model,
        "build_3dmm": {**build_3dmm, "population": str(out / "population"), "out": str(out / "basis")},
    }))
    return work, cfg


def test_rules_run_the_cli_by_absolute_path(tmp_path):
    """Without an activated shell, rule commands name the entry point beside the Python that
    runs Snakemake; config hifihead_cli overrides it."""
    source = tmp_path / "ict.tar.xz"
    source.touch()
    model = {"ict_source": str(source), "package": str(tmp_path / "ict")}
    work, cfg = workdir_with(tmp_path, "dry", SMALL, model)
    entry = Path(sys.executable).parent / "hifihead"
    for extra, want in (([], str(entry)), (["--config", "hifihead_cli=/opt/hh/bin/hifihead"], "/opt/hh/bin/hifihead")):
        res = snakemake(work, "-n", "-p", "build_3dmm", "--configfile", str(cfg), *extra, limit_s=120)
        assert res.returncode == 0, res.stdout + res.stderr
        commands = re.findall(r"^Shell command: (\S+) ", res.stdout + res.stderr, re.M)
        assert len(commands) == 1 + 2 + 1 + 1, res.stdout + res.stderr  # import, 2 shards, index, build
        assert set(commands) == {want}


def free_port_pair() -> int:
    """A port p with p and p + 1 free on localhost (slurmctld and slurmd)."""
    for port in range(16817, 17817, 2):
        try:
            with socket.socket() as a, socket.socket() as b:
                a.bind(("127.0.0.1", port))
                b.bind(("127.0.0.1", port + 1))
            return port
        except OSError:
            continue
    raise RuntimeError("no free port pair for the test cluster")


@pytest.fixture(scope="module")
def slurm_cluster(tmp_path_factory):
    """A running single-node SLURM: yields the environment for its client commands."""
    if os.geteuid() != 0:
        unavailable("the test cluster's slurmd runs jobs as their users: it needs root")
    if importlib.util.find_spec("snakemake_executor_plugin_slurm") is None:
        unavailable("snakemake-executor-plugin-slurm not installed (./run.sh setup-cluster)")
    if not Path("/usr/sbin/slurmctld").exists() and shutil.which("slurmctld") is None:
        if shutil.which("apt-get") is None:
            unavailable("SLURM is not installed and cannot be (no apt-get)")
        res = subprocess.run([str(SCRIPT), "install"], capture_output=True, text=True, timeout=900)
        if res.returncode != 0:
            unavailable(f"installing SLURM failed: {res.stderr[-2000:]}")
    home = tmp_path_factory.mktemp("slurm")
    env = {**os.environ, "HIFIHEAD_SLURM_PORT": str(free_port_pair()), "HIFIHEAD_SLURM_PARTITION": PARTITION}
    res = subprocess.run([str(SCRIPT), "start", str(home)], env=env, capture_output=True, text=True, timeout=180)
    try:
        if res.returncode == 3:
            unavailable(f"a real SLURM is configured here: {res.stderr.strip()}")
        if res.returncode != 0:
            logs = "".join(f"\n--- {p.name}\n{p.read_text()[-1500:]}" for p in home.glob("*.out"))
            pytest.fail(f"the test cluster did not start: {res.stderr}{logs}")
        yield {"SLURM_CONF": str(home / "slurm.conf")}
    finally:
        subprocess.run([str(SCRIPT), "stop", str(home)], timeout=120)


def declared_resources(log: str) -> dict[str, tuple[int, str]]:
    """rule name -> (threads, mem_mb) as Snakemake printed them for each job of a run."""
    out = {}
    for block in re.split(r"\n(?=\[.*\d{4}\]\n(?:local)?rule )", log):
        m = re.search(r"^(?:local)?rule (\w+):", block, re.M)
        mem = re.search(r"^\s*resources:.*\bmem_mb=(\d+)", block, re.M)
        if m and mem:
            threads = re.search(r"^\s*threads: (\d+)", block, re.M)
            out[m.group(1)] = (int(threads.group(1)) if threads else 1, mem.group(1))
    return out


def assert_same_outputs(a: Path, b: Path):
    """Equal trees: EXR pixels equal (headers may differ), JSON equal but for the run's own
    folder, every other file byte for byte."""
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file() and p.name != ".snakemake_timestamp")
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file() and p.name != ".snakemake_timestamp")
    assert files
    for rel in files:
        if rel.suffix == ".exr":
            assert np.array_equal(read_exr(a / rel), read_exr(b / rel)), rel
        elif rel.suffix == ".json":
            assert (a / rel).read_text().replace(str(a.parent), "<run>") == \
                (b / rel).read_text().replace(str(b.parent), "<run>"), rel
        else:
            assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel


def test_build_3dmm_through_slurm_equals_a_local_run(slurm_cluster, ict_model_dir, tmp_path):
    model = {"ict_source": str(shared("ict-facekit", "ict-facekit-light.tar.xz")), "package": str(ict_model_dir)}
    local_work, local_cfg = workdir_with(tmp_path, "local", SMALL, model)
    t0 = time.monotonic()
    res = snakemake(local_work, "--cores", "2", "build_3dmm", "--configfile", str(local_cfg), limit_s=300)
    local_s = time.monotonic() - t0
    assert res.returncode == 0, res.stderr[-3000:]

    # the user's part of a run: the partition (and account, where charged) in a profile of their own
    override = tmp_path / "override"
    override.mkdir()
    (override / "config.yaml").write_text(yaml.safe_dump({
        "default-resources": {"slurm_partition": PARTITION, "mem_mb": 2000, "runtime": 30},
        "slurm-init-seconds-before-status-checks": 2,  # fast polling for a test this small
    }))
    work, cfg = workdir_with(tmp_path, "slurm", SMALL, model)
    t0 = time.monotonic()
    res = snakemake(work, "build_3dmm", "--configfile", str(cfg), "--profile", str(REPO / "profiles" / "slurm"),
                    "--profile", str(override), limit_s=480, env=slurm_cluster)
    slurm_s = time.monotonic() - t0
    print(f"build_3dmm {SMALL}: local --cores 2 {local_s:.0f} s, SLURM {slurm_s:.0f} s")
    assert res.returncode == 0, res.stderr[-5000:]

    # every job went through the scheduler, with the threads and memory its rule declares
    queue = subprocess.run(["squeue", "--states=all", "--noheader", "--format=%i|%T|%k|%C|%m|%P"],
                           env={**os.environ, **slurm_cluster}, capture_output=True, text=True, check=True)
    rows = [line.split("|") for line in queue.stdout.split()]
    jobs = {comment: (state, int(cpus), mem, part) for _, state, comment, cpus, mem, part in rows}
    assert sorted(jobs) == ["rule_build_3dmm", "rule_population_index",
                            "rule_population_shard_wildcards_0", "rule_population_shard_wildcards_1"]
    declared = declared_resources(res.stdout + res.stderr)
    assert set(declared) == {"population_shard", "population_index", "build_3dmm"}
    for comment, (state, cpus, mem, part) in jobs.items():
        rule = re.sub(r"^rule_|_wildcards_.*$", "", comment)
        assert (state, cpus, mem, part) == ("COMPLETED", declared[rule][0], declared[rule][1] + "M", PARTITION)

    assert_same_outputs(tmp_path / "local" / "population", tmp_path / "slurm" / "population")
    assert_same_outputs(tmp_path / "local" / "basis", tmp_path / "slurm" / "basis")
