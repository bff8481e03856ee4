"""hifihead: high-fidelity riggable 3D heads from RGB-D selfies.

Libraries (``hifihead.model``, ``hifihead.capture``, ``hifihead.artefacts``, ...) know nothing
of command lines or Snakemake; ``hifihead.stages`` holds the thin click wrappers that make
them the ``hifihead <stage>`` commands.
"""

__version__ = "0.1.0"
