"""Timing of a stage as a user runs it: the whole command in a fresh process, N times.

Shared by the bench_<stage>.py scripts. Each run records the command's wall time (Python
start-up, imports, model loading and writing included), its CPU time (user + sys of the
child) and the stage's own ``timings`` from its JSON document. Medians are the headline (a
best-of-N flatters a shared machine); the best run and the load average are printed too.
"""

from __future__ import annotations

import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path


@dataclass
class Run:
    wall_s: float
    cpu_s: float
    timings: dict


def time_command(cmd: list[str], document: Path, runs: int, name: str) -> list[Run]:
    """Run ``cmd`` ``runs`` times; after each, read the stage's JSON ``document`` (its
    ``timings``). Exits with the command's stderr when it fails."""
    out = []
    for _ in range(runs):
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        p = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, env=os.environ.copy())
        wall = time.perf_counter() - t
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        if p.returncode != 0:
            sys.exit(f"{name} failed ({p.returncode}):\n{p.stderr}")
        timings = json.loads(Path(document).read_text()).get("timings") or {}
        out.append(Run(wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime), timings))
    return out


@dataclass
class Measured:
    """One command's process tree: wall, CPU (user + sys of it and the processes it waited
    for), start-up (None unless the command is a hifihead stage, see cli._stamp_start), peak
    RSS (ru_maxrss: its largest process), the exit code, and the 1-min load at its start."""
    wall_s: float
    cpu_s: float
    startup_s: float | None
    rss_mb: float
    returncode: int
    load: float


def measure_command(cmd: list[str], cwd: Path | None = None) -> Measured:
    """Run ``cmd`` once in a fresh process and measure it by os.wait4 (its own rusage, not
    the sum over every child this process has had). A hifihead stage in it writes the time
    its own code begins to $HIFIHEAD_STARTED_FILE; start-up = that minus the spawn."""
    with tempfile.NamedTemporaryFile("r", suffix=".started") as stamp:
        env = dict(os.environ, HIFIHEAD_STARTED_FILE=stamp.name)
        load = os.getloadavg()[0]
        t_wall, t_clock = time.perf_counter(), time.time()
        p = subprocess.Popen([str(c) for c in cmd], cwd=cwd, env=env)
        _, status, ru = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t_wall
        p.returncode = os.waitstatus_to_exitcode(status)
        text = Path(stamp.name).read_text().strip()
    startup = float(text) - t_clock if text else None
    return Measured(wall, ru.ru_utime + ru.ru_stime, startup, ru.ru_maxrss / 1024, p.returncode, load)


# A fixed single-threaded workload of the kinds the stages run (BLAS products, a sort, array
# arithmetic, interpreted Python), timed in a fresh interpreter: the machine's speed at that
# moment, so that runs made minutes apart can be told apart by more than the load average
# (this machine's speed changes by 30-50 % within the hour, in CPU seconds too).
_REFERENCE = """
import time
import numpy as np
rng = np.random.default_rng(0)
a, x = rng.random((300, 300)), rng.random(2_000_000)
def work():
    for _ in range(100):
        a @ a
    np.sort(x)
    np.sqrt(x * x + 1.0).sum()
    sum(i * i for i in range(1_000_000))
times = []
for _ in range(3):
    t = time.process_time()
    work()
    times.append(time.process_time() - t)
print(sorted(times)[1])
"""


def machine_reference() -> float:
    """CPU seconds of the reference workload (median of 3 in one fresh process, BLAS on one
    thread): smaller is a faster moment of the machine."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    p = subprocess.run([sys.executable, "-c", _REFERENCE], capture_output=True, text=True, env=env, check=True)
    return float(p.stdout.strip())


def with_reference(run):
    """``run()``'s result and the machine reference around it: the mean of one taken before and
    one after (the run's moment)."""
    before = machine_reference()
    out = run()
    return out, (before + machine_reference()) / 2


def summary(title: str, runs: list[Run]) -> None:
    """Print medians (headline), best and all runs, and the median run's stage breakdown."""
    walls = [r.wall_s for r in runs]
    stage = [r.timings.get("total_s") for r in runs if isinstance(r.timings.get("total_s"), (int, float))]
    median_run = sorted(runs, key=lambda r: r.wall_s)[len(runs) // 2]
    print(f"{title}: {len(runs)} runs of the whole command")
    print(f"  wall median {statistics.median(walls):.2f} s, best {min(walls):.2f} s   all: "
          + ", ".join(f"{w:.2f}" for w in walls))
    print(f"  cpu  median {statistics.median(r.cpu_s for r in runs):.2f} s")
    if stage:
        print(f"  stage total_s median {statistics.median(stage):.2f} s, best {min(stage):.2f} s")
    print("  stage breakdown (median run): " + ", ".join(
        f"{k} {v:.2f}" for k, v in median_run.timings.items()
        if isinstance(v, (int, float)) and not k.startswith("total")))
    print(f"  load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
