"""The console script ends a successful command without the interpreter's teardown (0.5-0.7 s
after optimize's torch, ~0.1 s for the other stages), and only then: what it printed arrives
whole, a failure and a live non-daemon thread take the normal exit."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from hifihead.cli import STAGES

TOOLS = Path(__file__).resolve().parents[1] / "tools"


def _console_script(argv: list[str], before: str = "") -> subprocess.CompletedProcess:
    """``hifihead ARGV`` as the console script runs it, stdout and stderr piped (block-buffered),
    after ``before``; an atexit handler prints 'teardown ran' when the normal exit happens."""
    code = ("import atexit, sys\n"
            "atexit.register(lambda: print('teardown ran', file=sys.stderr))\n"
            f"{before}\n"
            "from hifihead.cli import main\n"
            f"sys.argv = ['hifihead', *{argv!r}]\n"
            "main()\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TOOLS), os.environ.get("PYTHONPATH", "")]))
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)


def test_a_successful_command_skips_the_teardown_and_prints_everything():
    p = _console_script(["--help"])
    assert p.returncode == 0, p.stderr
    listed = [line.split()[0] for line in p.stdout.split("Commands:")[1].splitlines() if line.startswith("  ")]
    assert listed == list(STAGES)           # the whole text, to the last command's line
    assert "teardown ran" not in p.stderr


def test_a_failed_command_exits_normally(tmp_path):
    p = _console_script(["ingest", str(tmp_path / "missing"), "--out", str(tmp_path / "out")])
    assert p.returncode == 2
    assert p.stderr.splitlines()[0].startswith("error: ") and "missing" in p.stderr
    assert "teardown ran" in p.stderr
    assert not (tmp_path / "out").exists()


def test_a_live_thread_is_waited_for():
    # a non-daemon thread still working when the command returns: the normal exit joins it
    p = _console_script(["--version"], before=(
        "import threading, time\n"
        "threading.Thread(target=lambda: (time.sleep(0.3), print('thread done', file=sys.stderr))).start()"))
    assert p.returncode == 0, p.stderr
    assert "thread done" in p.stderr and "teardown ran" in p.stderr
    assert p.stdout.startswith("hifihead, version")
