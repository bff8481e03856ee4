"""Benchmark cluster runs: a small ``snakemake build_3dmm`` locally (``--cores 2``) and through
``profiles/slurm`` on a throw-away single-node SLURM (scripts/slurm_single_node.sh, as root),
for several delays before the first status check (``slurm-init-seconds-before-status-checks``).

For each SLURM run: the wall time, each job's run time in SLURM, and the status-polling delay:
how long after a job ended in SLURM Snakemake logged it finished. The machine's cores are
shared, so the load average is recorded with each number.

    .venv/bin/python scripts/bench_slurm.py --inits 2 20 40

Results: results/bench_slurm/bench.json.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts" / "slurm_single_node.sh"
BARE_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"


def load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def run_folder(out: Path, name: str, sizes: dict) -> Path:
    work = out / name / "work"
    work.mkdir(parents=True)
    shutil.copy(REPO / "config.yaml", work)
    b3 = {**sizes, "population": str(out / name / "population"), "out": str(out / name / "basis")}
    (work / "small.yaml").write_text(yaml.safe_dump({"build_3dmm": b3}))
    return work


def snakemake(work: Path, *args: str, env: dict | None = None) -> tuple[float, str]:
    """Wall seconds and log of ``snakemake build_3dmm`` in work, with no venv on PATH."""
    t0 = time.monotonic()
    res = subprocess.run(["timeout", "-s", "INT", "900", sys.executable, "-m", "snakemake",
                          "-s", str(REPO / "Snakefile"), "build_3dmm", "--configfile", "small.yaml", *args],
                         cwd=work, env={**os.environ, "PATH": BARE_PATH, **(env or {})},
                         capture_output=True, text=True)
    wall = time.monotonic() - t0
    (work / "snakemake.log").write_text(res.stdout + res.stderr)
    if res.returncode != 0:
        sys.exit(f"snakemake failed in {work}: see snakemake.log there")
    return wall, res.stdout + res.stderr


def seconds(elapsed: str) -> int:
    """squeue's [D-]HH:MM:SS or MM:SS as seconds."""
    days, _, hms = elapsed.rpartition("-")
    parts = [int(p) for p in hms.split(":")]
    while len(parts) < 3:
        parts.insert(0, 0)
    return int(days or 0) * 86400 + parts[0] * 3600 + parts[1] * 60 + parts[2]


def polling_delays(log: str, env: dict) -> list[dict]:
    """Per SLURM job of the run in log: rule, run seconds, seconds from its end to Snakemake's
    'Finished' line for it."""
    run_id = re.search(r"SLURM run ID: (\S+)", log).group(1)
    q = subprocess.run(["squeue", "--states=all", "--noheader", "--name", run_id, "--format=%i|%k|%M|%e"],
                       env={**os.environ, **env}, capture_output=True, text=True, check=True)
    # the plugin logs each submission as "Job <snakemake id> has been submitted with SLURM jobid <id>"
    sm_id = {slurm: sm for sm, slurm in re.findall(r"Job (\d+) has been submitted with SLURM jobid (\d+)", log)}
    finished = {m[1]: datetime.strptime(m[0], "%a %b %d %H:%M:%S %Y")
                for m in re.findall(r"\[(\w{3} \w{3} +\d+ [\d:]+ \d{4})\]\nFinished jobid: (\d+)", log)}
    rows = []
    for line in q.stdout.split():
        slurm_id, comment, elapsed, ended = line.split("|")
        seen = finished.get(sm_id.get(slurm_id))
        rows.append({"job": comment, "run_s": seconds(elapsed),
                     "seen_after_end_s": (seen - datetime.fromisoformat(ended)).total_seconds() if seen else None})
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--inits", type=int, nargs="+", default=[2, 20, 40])
    ap.add_argument("--sizes", default="n_heads=6,shard_size=2,seed=0,resolution=256,n_generated=400")
    ap.add_argument("--out", type=Path, default=Path("/tmp/hifihead-bench-slurm"))
    args = ap.parse_args()
    sizes = {k: int(v) for k, v in (kv.split("=") for kv in args.sizes.split(","))}
    shutil.rmtree(args.out, ignore_errors=True)
    report = {"sizes": sizes, "runs": []}

    wall, _ = snakemake(run_folder(args.out, "local", sizes), "--cores", "2")
    report["runs"].append({"name": "local --cores 2", "wall_s": round(wall, 1), "load_after": load()})
    print(report["runs"][-1], flush=True)

    cluster = args.out / "cluster"
    subprocess.run([str(SCRIPT), "start", str(cluster)], check=True, stdout=subprocess.DEVNULL)
    env = {"SLURM_CONF": str(cluster / "slurm.conf")}
    try:
        for init in args.inits:
            work = run_folder(args.out, f"slurm-init{init}", sizes)
            profile = work.parent / "profile"
            profile.mkdir()
            (profile / "config.yaml").write_text(yaml.safe_dump({
                "default-resources": {"slurm_partition": "hifihead-test", "mem_mb": 2000, "runtime": 30},
                "slurm-init-seconds-before-status-checks": init}))
            wall, log = snakemake(work, "--profile", str(REPO / "profiles" / "slurm"), "--profile", str(profile), env=env)
            report["runs"].append({"name": f"SLURM, first status check after {init} s", "wall_s": round(wall, 1),
                                   "load_after": load(), "jobs": polling_delays(log, env)})
            print(report["runs"][-1], flush=True)
    finally:
        subprocess.run([str(SCRIPT), "stop", str(cluster)])
    dest = REPO / "results" / "bench_slurm"
    dest.mkdir(parents=True, exist_ok=True)
    (dest / "bench.json").write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
