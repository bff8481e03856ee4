"""Benchmark of the per-capture DAG (ingest -> ... -> export) as Snakemake runs it.

    python scripts/bench_pipeline.py [--runs 3] [--capture demo] [--results results/bench]
    python scripts/bench_pipeline.py --imports [--runs 5]
    python scripts/bench_pipeline.py --dag [--runs 3] [--cores 2]
    python scripts/bench_pipeline.py --dag --configfile extra.yaml --capture NAME   (another capture)

The models (models/ict, albedo, texture, refine, head, hair) must exist: they are built once
and not timed. The stage commands are Snakemake's own (a dry run of the per-capture rules with
``--cores 2``, so the rules' threads and settings apply); each run starts from an empty
``RESULTS/CAPTURE`` and runs the stages one after another (in a DAG order), each in a
fresh process. Per stage and run:

- wall: seconds from spawning the stage's shell command to its exit;
- CPU: user + sys seconds of that process and the processes it waited for (os.wait4), the
  primary number on a shared machine: wall mostly measures the neighbours when the load
  average exceeds the 2 cores;
- start-up: seconds from the spawn to the moment the stage's own code begins (the CLI writes
  the time there when HIFIHEAD_STARTED_FILE is set: interpreter, imports of the stage module,
  click's parsing). An import deferred into the stage's code moves out of this column and into
  the rest of wall, so only imports a stage does not need make the whole faster;
- peak RSS: ru_maxrss of that process tree (its largest process), MB.

Medians over the runs are printed per stage, with the sum of the medians and the median
total, the load average (1 min) at each stage's start, the machine's reference time around each
run (see ``--dag``), and a JSON record under RESULTS.

``--dag`` instead times the DAG as users run it: ``snakemake --cores 2`` on the capture's export
(the per-capture rules only), from an empty ``RESULTS/CAPTURE`` each run, so independent jobs
(complete-head, rig and hair beside regional-fit and refine-maps) run at once and Snakemake's
own start-up and scheduling count: per run the wall, the CPU of the whole process tree and the load, medians printed, record
``RESULTS/bench_dag.json``; the wall of a dry run (Snakemake parsing the workflow and building
the DAG, no job) is printed beside it, and each job's start and end (its log file's birth and
last write, from the command's spawn): Snakemake's own time before the first job and after the
last. Before and after each run the machine's reference workload (``benchlib.machine_reference``:
a fixed single-threaded computation's CPU seconds) is timed, their mean printed and recorded:
this machine's speed changes by 30-50 % within the hour, CPU seconds included, which the load
average does not show.

``--configfile FILE`` is handed to every Snakemake call (merged over config.yaml): a file that
adds a capture under ``captures:`` (its source and, optionally, its ``model``) times that capture
with ``--capture`` naming it, e.g. one of the fitting evaluation's simulated captures.

``--compare BEFORE AFTER`` prints two such records side by side (markdown). Every mode runs the
stages with ``PYTHONPATH=<this checkout>/tools``, so a worktree of another commit that shares the
venv measures its own code (without it, the venv's editable install decides). ``--imports``
instead times ``import hifihead.stages.<stage>`` in a fresh interpreter
(wall and CPU of the import statement alone, median of the runs) and lists which of the
heavy libraries (torch, open3d, mediapipe, cv2, OpenImageIO, scipy, numba) it loaded.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
from benchlib import measure_command, with_reference  # noqa: E402

# the per-capture rules in a DAG order (everything downstream of the models)
RULES = ["ingest", "select_frames", "fit_init", "optimize", "regional_fit", "refine_maps",
         "complete_head", "rig", "hair", "head_textures", "export"]
HEAVY = ["torch", "open3d", "mediapipe", "cv2", "OpenImageIO", "scipy", "numba", "jsonschema"]


@dataclass
class StageRun:
    rule: str
    wall_s: float
    cpu_s: float
    startup_s: float | None
    rss_mb: float
    load: float


def config_args(results: Path, configfile: Path | None) -> list[str]:
    """Snakemake's configuration arguments: the extra config file, if any, and the results folder."""
    extra = ["--configfile", str(configfile.resolve())] if configfile else []
    return [*extra, "--config", f"results={results}"]


def stage_commands(capture: str, results: Path, configfile: Path | None = None) -> list[tuple[str, str]]:
    """(rule, shell command) of the capture's per-capture jobs, from Snakemake's dry run."""
    target = f"{results}/{capture}/export"
    cmd = ["snakemake", "-n", "-p", "--cores", "2", *config_args(results, configfile),
           "--allowed-rules", *RULES, "--", target]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if p.returncode != 0:
        sys.exit(f"snakemake dry run failed:\n{p.stdout}\n{p.stderr}")
    jobs, rule = [], None
    for line in p.stdout.splitlines():
        if m := re.match(r"^(?:localrule|rule) (\w+):", line):
            rule = m.group(1)
        elif line.startswith("Shell command: ") and rule:
            jobs.append((rule, line[len("Shell command: "):]))
            rule = None
    found = [r for r, _ in jobs]
    if sorted(found) != sorted(RULES):
        sys.exit(f"dry run scheduled {found}, expected {RULES}")
    return sorted(jobs, key=lambda j: RULES.index(j[0]))


def run_stage(rule: str, command: str) -> StageRun:
    """Run one stage's shell command in a fresh process tree and measure it (see module doc)."""
    m = measure_command(["bash", "-c", "set -euo pipefail; " + command], cwd=REPO)
    if m.returncode != 0:
        sys.exit(f"{rule} failed ({m.returncode}): {command}")
    return StageRun(rule, m.wall_s, m.cpu_s, m.startup_s, m.rss_mb, m.load)


def run_chain(jobs: list[tuple[str, str]]) -> tuple[list[StageRun], float]:
    """Each job once, one after another: their runs and the chain's wall seconds."""
    t = time.perf_counter()
    return [run_stage(rule, cmd) for rule, cmd in jobs], time.perf_counter() - t


def pipeline(a) -> None:
    results = a.results.resolve()
    shutil.rmtree(results / a.capture, ignore_errors=True)    # else the dry run skips what exists
    jobs = stage_commands(a.capture, results, a.configfile)
    (REPO / "logs" / a.capture).mkdir(parents=True, exist_ok=True)   # the rules' log: folders
    runs: list[list[StageRun]] = []
    references: list[float] = []
    for i in range(a.runs):
        shutil.rmtree(results / a.capture, ignore_errors=True)
        (stages, wall), ref = with_reference(lambda: run_chain(jobs))
        runs.append(stages)
        references.append(ref)
        print(f"run {i + 1}/{a.runs}: {wall:.1f} s wall, "
              f"{sum(s.cpu_s for s in runs[-1]):.1f} s CPU (machine reference {references[-1]:.3f} s)", flush=True)
        _record(results / "bench_pipeline.json", a.capture, jobs, runs, references)   # kept if a later run fails

    med = statistics.median
    print(f"\nper-capture DAG of '{a.capture}', medians of {a.runs} runs "
          f"({os.cpu_count()} cores; load = 1-min load average at the stage's start, min-max)")
    print(f"{'stage':<15}{'CPU s':>8}{'wall s':>8}{'start-up s':>11}{'RSS MB':>8}{'load':>11}")
    for k, (rule, _) in enumerate(jobs):
        col = [r[k] for r in runs]
        starts = [s.startup_s for s in col if s.startup_s is not None]
        loads = [s.load for s in col]
        print(f"{rule:<15}{med(s.cpu_s for s in col):8.2f}{med(s.wall_s for s in col):8.2f}"
              f"{(med(starts) if starts else float('nan')):11.2f}{med(s.rss_mb for s in col):8.0f}"
              f"{min(loads):6.1f}-{max(loads):<4.1f}")
    totals = [(sum(s.cpu_s for s in r), sum(s.wall_s for s in r),
               sum(s.startup_s or 0.0 for s in r), max(s.rss_mb for s in r)) for r in runs]
    print(f"{'total (median)':<15}{med(t[0] for t in totals):8.2f}{med(t[1] for t in totals):8.2f}"
          f"{med(t[2] for t in totals):11.2f}{med(t[3] for t in totals):8.0f}")
    print(f"record: {results / 'bench_pipeline.json'}")


def dag(a) -> None:
    results = a.results.resolve()
    target = f"{results}/{a.capture}/export"
    cmd = ["snakemake", "--cores", str(a.cores), "--quiet", "all", *config_args(results, a.configfile),
           "--allowed-rules", *RULES, "--", target]
    (REPO / "logs" / a.capture).mkdir(parents=True, exist_ok=True)
    runs = []
    for i in range(a.runs):
        shutil.rmtree(results / a.capture, ignore_errors=True)
        quiet = " > /dev/null 2>&1"     # Snakemake's job listing; its logs: logs/CAPTURE/*.log
        dry = measure_command(["bash", "-c", shlex.join([cmd[0], "-n", *cmd[1:]]) + quiet], cwd=REPO)
        (t0, m), ref = with_reference(lambda: (time.time(), measure_command(["bash", "-c", shlex.join(cmd) + quiet],
                                                                            cwd=REPO)))
        if m.returncode != 0 or dry.returncode != 0:
            sys.exit(f"snakemake failed ({m.returncode}): {' '.join(cmd)}")
        jobs = job_timeline(REPO / "logs" / a.capture, t0)
        runs.append({"wall_s": m.wall_s, "cpu_s": m.cpu_s, "rss_mb": m.rss_mb, "load": m.load,
                     "dry_run_wall_s": dry.wall_s, "reference_s": ref, "jobs": jobs})
        first, last = min(v[0] for v in jobs.values()), max(v[1] for v in jobs.values())
        print(f"run {i + 1}/{a.runs}: {m.wall_s:.1f} s wall, {m.cpu_s:.1f} s CPU (load {m.load:.1f}, "
              f"machine reference {ref:.3f} s); "
              f"dry run {dry.wall_s:.1f} s; first job at {first:.2f} s, Snakemake's exit "
              f"{m.wall_s - last:.2f} s after the last job's log", flush=True)
        print("  " + ", ".join(f"{r} {b:.2f}-{e:.2f}" for r, (b, e) in sorted(jobs.items(), key=lambda kv: kv[1])),
              flush=True)
        (results / "bench_dag.json").write_text(json.dumps({"capture": a.capture, "cores": a.cores,
                                                            "command": cmd, "runs": runs}, indent=1))
    med = statistics.median
    print(f"\n`{' '.join(cmd[:3])} ...` on '{a.capture}' (the per-capture DAG, models built), medians of "
          f"{a.runs}: {med(r['wall_s'] for r in runs):.1f} s wall, {med(r['cpu_s'] for r in runs):.1f} s CPU, "
          f"peak RSS {max(r['rss_mb'] for r in runs):.0f} MB, load {min(r['load'] for r in runs):.1f}-"
          f"{max(r['load'] for r in runs):.1f}; dry run {med(r['dry_run_wall_s'] for r in runs):.1f} s wall; "
          f"machine reference {min(r['reference_s'] for r in runs):.3f}-{max(r['reference_s'] for r in runs):.3f} s")
    print(f"record: {results / 'bench_dag.json'}")


def job_timeline(logs: Path, t0: float) -> dict[str, tuple[float, float]]:
    """Per rule, the seconds from ``t0`` (the Snakemake command's spawn) to its job's log being
    created and last written (the job's start and end as the files show them: GNU stat's
    birth time, %W, and modification time)."""
    out = {}
    for rule in RULES:
        log = logs / f"{rule}.log"
        born, written = subprocess.run(["stat", "-c", "%.3W %.3Y", str(log)], capture_output=True, text=True,
                                       check=True).stdout.split()
        out[rule] = (round(float(born) - t0, 3), round(float(written) - t0, 3))
    return out


def _record(path: Path, capture: str, jobs: list[tuple[str, str]], runs: list[list[StageRun]],
            references: list[float]) -> None:
    path.write_text(json.dumps({"capture": capture, "cores": os.cpu_count(), "commands": dict(jobs),
                                "runs": [[asdict(s) for s in r] for r in runs], "reference_s": references},
                               indent=1))


STAGE_MODULES = ["ingest", "select_frames", "fit_init", "optimize", "regional_fit", "refine_maps",
                 "complete_head", "rig", "hair", "head_textures", "export"]

_IMPORT_PROBE = """
import sys, time, json
t, c = time.perf_counter(), time.process_time()
import hifihead.stages.{m}
w, c = time.perf_counter() - t, time.process_time() - c
print(json.dumps([w, c, [h for h in {heavy!r} if h in sys.modules]]))
"""


def imports(a) -> None:
    env = dict(os.environ, PYTHONPATH=str(REPO / "tools"))
    print(f"import of each stage module in a fresh interpreter, median of {a.runs} "
          f"(load {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    print(f"{'stage module':<15}{'wall s':>8}{'CPU s':>8}  heavy libraries loaded")
    for m in STAGE_MODULES:
        probes = []
        for _ in range(a.runs):
            p = subprocess.run([sys.executable, "-c", _IMPORT_PROBE.format(m=m, heavy=HEAVY)],
                               capture_output=True, text=True, env=env, cwd=REPO)
            if p.returncode != 0:
                sys.exit(f"import of hifihead.stages.{m} failed:\n{p.stderr}")
            probes.append(json.loads(p.stdout.strip().splitlines()[-1]))
        w = statistics.median(x[0] for x in probes)
        c = statistics.median(x[1] for x in probes)
        print(f"{m:<15}{w:8.2f}{c:8.2f}  {', '.join(probes[0][2]) or '-'}", flush=True)


def _medians(record: dict) -> dict[str, dict[str, float]]:
    """Per rule: medians of a record's runs (cpu, wall, start-up, RSS) and the load range."""
    med = statistics.median
    out = {}
    for k, rule in enumerate(record["commands"]):
        col = [r[k] for r in record["runs"]]
        out[rule] = {"cpu": med(s["cpu_s"] for s in col), "wall": med(s["wall_s"] for s in col),
                     "startup": med(s["startup_s"] or 0.0 for s in col), "rss": med(s["rss_mb"] for s in col),
                     "load_lo": min(s["load"] for s in col), "load_hi": max(s["load"] for s in col)}
    runs = record["runs"]
    out["total"] = {"cpu": med(sum(s["cpu_s"] for s in r) for r in runs),
                    "wall": med(sum(s["wall_s"] for s in r) for r in runs),
                    "startup": med(sum(s["startup_s"] or 0.0 for s in r) for r in runs),
                    "rss": med(max(s["rss_mb"] for s in r) for r in runs),
                    "load_lo": min(s["load"] for r in runs for s in r), "load_hi": max(s["load"] for r in runs for s in r)}
    return out


def compare(before: Path, after: Path) -> None:
    """A markdown table of two records' medians: CPU, wall, start-up, peak RSS, before -> after."""
    b, a = (_medians(json.loads(Path(x).read_text())) for x in (before, after))
    print("| stage | CPU s | wall s | start-up s | peak RSS MB | load (1 min) |")
    print("|---|---|---|---|---|---|")
    for rule in b:
        if rule not in a:
            continue
        x, y = b[rule], a[rule]
        name = f"**{rule}**" if rule == "total" else rule.replace("_", "-")
        print(f"| {name} | {x['cpu']:.1f} -> {y['cpu']:.1f} | {x['wall']:.1f} -> {y['wall']:.1f} "
              f"| {x['startup']:.2f} -> {y['startup']:.2f} | {x['rss']:.0f} -> {y['rss']:.0f} "
              f"| {x['load_lo']:.0f}-{x['load_hi']:.0f} / {y['load_lo']:.0f}-{y['load_hi']:.0f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--capture", default="demo")
    ap.add_argument("--results", type=Path, default=REPO / "results/bench")
    ap.add_argument("--configfile", type=Path, help="a config file merged over config.yaml (e.g. adding the capture)")
    ap.add_argument("--imports", action="store_true", help="time each stage module's import instead")
    ap.add_argument("--dag", action="store_true", help="time 'snakemake --cores N' on the capture instead")
    ap.add_argument("--cores", type=int, default=2, help="--cores of the --dag run")
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("BEFORE", "AFTER"),
                    help="print a markdown table of two bench_pipeline.json records instead")
    a = ap.parse_args()
    if a.runs < 1:
        ap.error("--runs must be >= 1")
    # the stages (and Snakemake's jobs) import this checkout's hifihead: a second worktree that
    # shares the venv would otherwise run the code the venv's editable install points to
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO / "tools"), os.environ.get("PYTHONPATH")]))
    if a.compare:
        return compare(*a.compare)
    (imports if a.imports else dag if a.dag else pipeline)(a)


if __name__ == "__main__":
    main()
