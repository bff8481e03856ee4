"""The ``hifihead`` command: one click group, one subcommand per pipeline stage."""

from __future__ import annotations

import sys

import click

from . import __version__
from .errors import InputError
from .stages import ingest, model, score, synth


class _Group(click.Group):
    """Turns InputError into one line on stderr and exit status 2; anything else is a bug."""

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


cli.add_command(model.model)
cli.add_command(ingest.ingest)
cli.add_command(synth.synth)
cli.add_command(score.score)


def main() -> None:
    cli(prog_name="hifihead")
