"""The ``hifihead`` command: one click group, one subcommand per pipeline stage.

Stage modules are imported only when their command runs (or its help is shown), so a
command does not pay for the libraries of every other stage.
"""

from __future__ import annotations

import functools
import importlib
import os
import signal
import sys

import click

from . import __version__
from .errors import InputError, Interrupted, OutputError, install_interrupt_handlers

# command name -> (module under hifihead.stages, attribute), in pipeline order
STAGES = {
    "model": ("model", "model"),
    "synth": ("synth", "synth"),
    "ingest": ("ingest", "ingest"),
    "select-frames": ("select_frames", "select_frames"),
    "fit-init": ("fit_init", "fit_init"),
    "optimize": ("optimize", "optimize"),
    "regional-fit": ("regional_fit", "regional_fit"),
    "refine-maps": ("refine_maps", "refine_maps"),
    "complete-head": ("complete_head", "complete_head"),
    "rig": ("rig", "rig"),
    "hair": ("hair", "hair"),
    "head-textures": ("head_textures", "head_textures"),
    "export": ("export", "export"),
    "report": ("report", "report"),
    "baseline": ("baseline", "baseline"),
    "score": ("score", "score"),
    "build-3dmm": ("build_3dmm", "build_3dmm"),
}


class _Group(click.Group):
    """Lazy subcommands, and the one place where a stage's failures become one line:
    InputError/OutputError and any OSError carrying an errno print ``error: PATH: PROBLEM`` and
    exit 2; SIGINT/SIGTERM/SIGHUP end the stage (its temporary outputs removed) with exit
    128 + the signal number. Anything else is a bug and keeps its traceback (set HIFIHEAD_DEBUG=1
    to see the traceback of the others too)."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(STAGES)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in STAGES:
            return None
        module, attr = STAGES[name]
        return _check_out_first(getattr(importlib.import_module(f".stages.{module}", __package__), attr))

    def invoke(self, ctx: click.Context):
        restore_signals = install_interrupt_handlers()
        try:
            return super().invoke(ctx)
        except (InputError, OutputError, OSError, Interrupted) as e:
            if os.environ.get("HIFIHEAD_DEBUG") or (isinstance(e, OSError) and e.errno is None):
                raise
            click.echo(_one_line(e, ctx), err=True)
            sys.exit(128 + e.signum if isinstance(e, Interrupted) else 2)
        finally:
            restore_signals()


def _check_out_first(cmd: click.Command) -> click.Command:
    """Make ``cmd`` (and its subcommands) check its ``--out`` place (always a folder, the
    project's convention) before doing any work, so an unwritable or blocked output fails in a
    second, not after the computation."""
    for sub in getattr(cmd, "commands", {}).values():
        _check_out_first(sub)
    if cmd.callback is None or getattr(cmd.callback, "_checks_out", False) \
            or not any(p.name == "out" for p in cmd.params):
        return cmd
    run = cmd.callback

    @functools.wraps(run)
    def checked(*args, **kwargs):
        _stamp_start()
        out = kwargs.get("out")
        if out is not None:
            from .artefacts import check_output_place   # artefacts imports numpy
            check_output_place(out, folder=True)
        try:
            return run(*args, **kwargs)
        except Interrupted as e:                        # before any output was begun
            if out is not None and not e.outputs:
                e.outputs.append(out)
            raise

    checked._checks_out = True
    cmd.callback = checked
    return cmd


def _stamp_start() -> None:
    """Benchmarks (scripts/bench_pipeline.py) measure a stage's start-up: with
    HIFIHEAD_STARTED_FILE set, the wall-clock time (time.time()) at which the stage's own code
    begins (interpreter, imports and argument parsing done) is written to that file."""
    path = os.environ.get("HIFIHEAD_STARTED_FILE")
    if path:
        import time
        with open(path, "w") as f:
            f.write(repr(time.time()))


def _one_line(e: BaseException, ctx: click.Context) -> str:
    """The line printed for a stage that failed with ``e`` (see _Group)."""
    if isinstance(e, Interrupted):
        stage = f"hifihead {ctx.invoked_subcommand or ''}".strip()
        name = signal.Signals(e.signum).name
        if e.outputs:
            outputs = ", ".join(str(p) for p in dict.fromkeys(e.outputs))
            return f"interrupted: {stage} stopped by {name}; {outputs} not written, nothing partial left"
        return f"interrupted: {stage} stopped by {name}"
    if isinstance(e, OSError):
        names = " -> ".join(os.fsdecode(n) for n in (e.filename, e.filename2) if n is not None)
        return f"error: {names}: {e.strerror}" if names else f"error: {e.strerror}"
    return f"error: {e}"


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="hifihead")
def cli() -> None:
    """High-fidelity riggable 3D heads from RGB-D selfies.

    Pipeline: ingest -> select-frames -> fit-init -> optimize, then regional-fit -> refine-maps
    beside complete-head -> rig and hair; head-textures (the face maps on the completed head)
    -> export. Each stage reads and writes files (PLY in metres, EXR, PNG, JSON)
    and runs on its own; the Snakefile chains them.
    """


def main() -> None:
    """The console script: the command, then an exit without the interpreter's teardown when
    it succeeded (see _exit_at_once)."""
    try:
        cli(prog_name="hifihead")
    except SystemExit as e:
        if e.code in (None, 0):
            _exit_at_once()
        raise


def _exit_at_once() -> None:
    """End a successful command at once: its outputs are written and closed, and what is left
    is the interpreter freeing every module and array one by one, which nothing reads (0.5-0.7 s
    after optimize's torch and 900 MB, on a Snakemake job's critical path; the kernel frees the
    memory in one go). Falls back to the normal exit (returns) while anything the teardown
    would wait for is alive (a thread that is not a daemon, a child process) and under a
    profiler or tracer (``python -m cProfile``, coverage), which write their results at exit."""
    import threading
    mp = sys.modules.get("multiprocessing")
    main = threading.main_thread()
    if any(t is not main and not t.daemon for t in threading.enumerate()) \
            or (mp is not None and mp.active_children()) \
            or sys.getprofile() is not None or sys.gettrace() is not None:
        return
    try:
        for stream in (sys.stdout, sys.stderr):
            if stream is not None:
                stream.flush()
    except (OSError, ValueError):       # a closed or broken pipe: the normal exit reports it
        return
    os._exit(0)
