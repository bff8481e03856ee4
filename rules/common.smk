# Shared helpers for the rule files: paths of artefacts and config lookups.

from pathlib import Path

RESULTS = config["results"]
MODEL_DIR = config["model"]["package"]
# The shape basis of fit-init and optimize (config optimize.model: the ICT import or the
# augmented basis of build-3dmm); both stages must fit the same one.
FIT_MODEL = (config.get("optimize") or {}).get("model") or MODEL_DIR
# Stages and rules find the hifihead CLI on PATH (./run.sh puts .venv/bin first; with
# --sdm conda the rules' conda environment provides it).
HIFIHEAD = "hifihead"


def capture_config(name):
    return config["captures"][name]


def capture_sources(wildcards):
    src = capture_config(wildcards.capture)["source"]
    return [src] if isinstance(src, str) else list(src)
