# Shared helpers for the rule files: paths of artefacts and config lookups.

import shlex
import shutil
import sys
from pathlib import Path

from snakemake.settings.types import DeploymentMethod

RESULTS = config["results"]
MODEL_DIR = config["model"]["package"]
# The shape basis of fit-init and optimize (config optimize.model: the ICT import or the
# augmented basis of build-3dmm); both stages must fit the same one.
FIT_MODEL = (config.get("optimize") or {}).get("model") or MODEL_DIR


def hifihead_command():
    """The command the rules run for the hifihead CLI: config `hifihead_cli` when set;
    `hifihead` from the rule's environment under --sdm conda; else the entry point beside the
    Python running Snakemake, by absolute path, so that jobs on cluster nodes find it without
    an activated shell (that environment must be on a filesystem the nodes share)."""
    if config.get("hifihead_cli"):
        return config["hifihead_cli"]
    if DeploymentMethod.CONDA in workflow.deployment_settings.deployment_method:
        return "hifihead"
    beside = Path(sys.executable).parent / "hifihead"
    found = str(beside) if beside.is_file() else shutil.which("hifihead")
    return shlex.quote(found) if found else "hifihead"


HIFIHEAD = hifihead_command()


def capture_config(name):
    return config["captures"][name]


def capture_sources(wildcards):
    src = capture_config(wildcards.capture)["source"]
    return [src] if isinstance(src, str) else list(src)
