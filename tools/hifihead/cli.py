"""The ``hifihead`` command: one click group, one subcommand per pipeline stage.

Stage modules are imported only when their command runs (or its help is shown), so a
command does not pay for the libraries of every other stage.
"""

from __future__ import annotations

import importlib
import sys

import click

from . import __version__
from .errors import InputError

# command name -> (module under hifihead.stages, attribute), in pipeline order
STAGES = {
    "model": ("model", "model"),
    "synth": ("synth", "synth"),
    "ingest": ("ingest", "ingest"),
    "select-frames": ("select_frames", "select_frames"),
    "fit-init": ("fit_init", "fit_init"),
    "optimize": ("optimize", "optimize"),
    "hair": ("hair", "hair"),
    "baseline": ("baseline", "baseline"),
    "score": ("score", "score"),
    "build-3dmm": ("build_3dmm", "build_3dmm"),
}


class _Group(click.Group):
    """Lazy subcommands; InputError becomes one line on stderr and exit status 2 (anything
    else is a bug and keeps its traceback)."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(STAGES)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in STAGES:
            return None
        module, attr = STAGES[name]
        return getattr(importlib.import_module(f".stages.{module}", __package__), attr)

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except InputError as e:
            click.echo(f"error: {e}", err=True)
            sys.exit(2)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="hifihead")
def cli() -> None:
    """High-fidelity riggable 3D heads from RGB-D selfies.

    Pipeline: ingest -> select-frames -> fit-init -> optimize -> regional-fit -> refine-maps
    -> complete-head -> rig. Each stage reads and writes files (PLY in metres, EXR, PNG, JSON)
    and runs on its own; the Snakefile chains them.
    """


def main() -> None:
    cli(prog_name="hifihead")
