"""Before/after timing of per-capture stages on fixed inputs, two source trees interleaved.

    python scripts/bench_stages.py --inputs results/demo --tree BEFORE_TREE --tree . \\
        [--stages ingest select_frames ...] [--runs 3] [--work /tmp/bench_stages]

Each stage runs as Snakemake would run it (the shell command of the tree's own dry run of the
per-capture rules, ``scripts/bench_pipeline.py``), but reads its upstream folders from
``--inputs`` (a finished results/CAPTURE, e.g. of the main checkout) and writes under
``--work``, so optimize need not run and every stage of both trees sees the same inputs.
The trees take turns stage by stage and run by run, in ABBA order (the first tree first in
odd runs, second in even ones: on this machine the first of two back-to-back runs of a stage
was the slower by up to 0.4 s whichever tree it was), so both see the same load on a shared
machine; each tree runs with ``PYTHONPATH=TREE/tools``. Per stage and tree the medians of
CPU (user + sys of the process tree), wall, peak RSS and exit (seconds from the stage's last
line in its log to the end of its process: the interpreter's teardown) are printed as a
markdown table, with the load range, and the stage folders of the first run are left under
``WORK/<tree>/1/`` for ``scripts/compare_outputs.py``.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
from bench_pipeline import RULES  # noqa: E402
from benchlib import measure_command  # noqa: E402

RESULTS = "/bench-stages-results"        # a placeholder results folder for the dry run


def tree_commands(tree: Path, capture: str) -> dict[str, tuple[str, str]]:
    """rule -> (shell command, output folder name) from ``tree``'s own Snakemake dry run."""
    cmd = ["snakemake", "-n", "-p", "--cores", "2", "--config", f"results={RESULTS}",
           "--allowed-rules", *RULES, "--", f"{RESULTS}/{capture}/export"]
    p = subprocess.run(cmd, cwd=tree, capture_output=True, text=True)
    if p.returncode != 0:
        sys.exit(f"dry run in {tree} failed:\n{p.stdout}\n{p.stderr}")
    out, rule = {}, None
    for line in p.stdout.splitlines():
        if m := re.match(r"^(?:localrule|rule) (\w+):", line):
            rule = m.group(1)
        elif line.startswith("Shell command: ") and rule:
            command = line[len("Shell command: "):]
            folder = re.search(rf"--out {re.escape(RESULTS)}/{capture}/([\w-]+)", command).group(1)
            out[rule] = (command, folder)
            rule = None
    return out


def localise(command: str, capture: str, inputs: Path, out: Path) -> str:
    """The command reading upstream folders from ``inputs`` and writing to ``out``."""
    command = re.sub(rf"--out {re.escape(RESULTS)}/{capture}/[\w-]+", f"--out {out}", command)
    command = command.replace(f"{RESULTS}/{capture}/", f"{inputs}/")
    return re.sub(r">\s*\S+\.log 2>&1", f"> {out}.log 2>&1", command)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--inputs", type=Path, required=True, help="a finished results/CAPTURE folder")
    ap.add_argument("--tree", type=Path, action="append", required=True, help="a source tree (twice: before, after)")
    ap.add_argument("--stages", nargs="+", default=[r for r in RULES if r != "optimize"])
    ap.add_argument("--capture", default="demo")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_stages"))
    a = ap.parse_args()
    trees = [t.resolve() for t in a.tree]
    names = [f"{k}-{t.name}" for k, t in enumerate(trees)]
    commands = [tree_commands(t, a.capture) for t in trees]
    inputs = a.inputs.resolve()
    m: dict[tuple[str, str], list] = {}
    exits: dict[tuple[str, str], list[float]] = {}
    for run in range(1, a.runs + 1):
        turn = list(zip(trees, names, commands))
        for rule in a.stages:
            for tree, name, cmds in (turn if run % 2 else turn[::-1]):
                command, folder = cmds[rule]
                out = a.work.resolve() / name / str(run) / folder
                subprocess.run(["rm", "-rf", str(out)], check=True)
                out.parent.mkdir(parents=True, exist_ok=True)
                os.environ["PYTHONPATH"] = str(tree / "tools")      # measure_command passes os.environ on
                r = measure_command(["bash", "-c", "set -euo pipefail; " + localise(command, a.capture, inputs, out)],
                                    cwd=tree)
                ended = time.time()
                if r.returncode != 0:
                    sys.exit(f"{rule} failed in {tree} ({r.returncode}); log {out}.log")
                m.setdefault((rule, name), []).append(r)
                exits.setdefault((rule, name), []).append(ended - Path(f"{out}.log").stat().st_mtime)
                if run > 1:         # only the first run's folders are kept (an ingest's is ~125 MB)
                    subprocess.run(["rm", "-rf", str(out)], check=True)
                print(f"run {run} {rule:<14} {name:<20} CPU {r.cpu_s:6.2f} s  wall {r.wall_s:6.2f} s  "
                      f"RSS {r.rss_mb:5.0f} MB  load {r.load:.1f}", flush=True)
    med = statistics.median
    print(f"\nmedians of {a.runs} runs, {' -> '.join(names)} (inputs {inputs})\n")
    print("| stage | CPU s | wall s | peak RSS MB | exit s | load (1 min) |")
    print("|---|---|---|---|---|---|")
    sums = [[0.0, 0.0] for _ in names]
    for rule in a.stages:
        cols = [m[(rule, n)] for n in names]
        for k, c in enumerate(cols):
            sums[k][0] += med(x.cpu_s for x in c)
            sums[k][1] += med(x.wall_s for x in c)
        loads = [x.load for c in cols for x in c]
        cell = lambda f, p: " -> ".join(f"{med(f(x) for x in c):.{p}f}" for c in cols)  # noqa: E731
        print(f"| {rule.replace('_', '-')} | {cell(lambda x: x.cpu_s, 2)} | {cell(lambda x: x.wall_s, 1)} "
              f"| {cell(lambda x: x.rss_mb, 0)} | {' -> '.join(f'{med(exits[(rule, n)]):.2f}' for n in names)} "
              f"| {min(loads):.0f}-{max(loads):.0f} |")
    print(f"| **sum** | {' -> '.join(f'{s[0]:.2f}' for s in sums)} | {' -> '.join(f'{s[1]:.1f}' for s in sums)} | | | |")


if __name__ == "__main__":
    main()
