# Shared helpers of the workflow (paths of artefacts, config lookups, input functions);
# the files under rules/ hold only rules, as Snakemake's linter asks.

import json
import shlex
import shutil
import sys
from pathlib import Path

from snakemake.settings.types import DeploymentMethod

RESULTS = config["results"]
MODEL_DIR = config["model"]["package"]
# The shape basis of fit-init and optimize (config optimize.model: by default the combined
# basis of rule combine_basis, or the ICT import); both stages must fit the same one. A
# capture may name its own (captures.NAME.model: the demo's is the small build's).
FIT_MODEL = (config.get("optimize") or {}).get("model") or MODEL_DIR


def fit_model(wildcards):
    """The shape basis the capture is fitted with: captures.NAME.model, else optimize.model."""
    return capture_config(wildcards.capture).get("model") or FIT_MODEL


def shape_builds():
    """The shape-basis builds of rules/build_3dmm.smk, rule-name suffix -> settings: '' the
    full-size default (config build_3dmm), '_demo' the same build at build_3dmm.demo's sizes
    into folders of its own; each with its number of population shards."""
    b3 = dict(config["build_3dmm"])
    demo = b3.pop("demo", None)
    builds = {"": b3, **({"_demo": {**b3, **demo}} if demo else {})}
    return {k: {**b, "n_shards": -(-b["n_heads"] // b["shard_size"])} for k, b in builds.items()}


SHAPE_BUILDS = shape_builds()


def shard_first(build):
    """params function: the first subject of a population shard of ``build``."""
    return lambda wildcards: int(wildcards.shard) * build["shard_size"]


def shard_count(build):
    """params function: the subjects in a shard (the last holds the remainder when n_heads is
    not a multiple of shard_size)."""
    return lambda wildcards: min(build["shard_size"], build["n_heads"] - int(wildcards.shard) * build["shard_size"])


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


def ict_source():
    src = config["model"]["ict_source"]
    if src != "auto":
        return src
    from hifihead.model.ict_source import locate_source
    return str(locate_source(Path(workflow.basedir)))


def optimize_sets(d, prefix=""):
    """The optimize: mapping as --set KEY=VALUE options (values as JSON, which YAML reads)."""
    out = []
    for k, v in d.items():
        if not prefix and k == "model":
            continue
        if isinstance(v, dict) and k != "depth_clip_mm2":
            out += optimize_sets(v, f"{prefix}{k}.")
        else:
            out.append(f"--set {shlex.quote(f'{prefix}{k}={json.dumps(v)}')}")
    return out


def capture_truth(wildcards):
    """The capture's ground-truth folder (config captures.NAME.truth), for simulated captures."""
    return capture_config(wildcards.capture)["truth"]


def captures_with_truth():
    return [c for c, v in config["captures"].items() if v.get("truth")]


def report_inputs(wildcards):
    c = wildcards.capture
    folders = [rules.ingest.output.capture, rules.select_frames.output.views, rules.fit_init.output.fit,
               rules.optimize.output.fit, rules.regional_fit.output.fit, rules.refine_maps.output.maps,
               rules.complete_head.output.head, rules.rig.output.rig, rules.hair.output.hair,
               rules.head_textures.output.textures,
               rules.export.output.export]
    if c in captures_with_truth():
        folders.append(rules.score_geometry.output.score)
    return [f.format(capture=c) for f in folders]


def release_rate_limiter():
    """Cancel the timer threads Snakemake's job-rate limiter leaves behind: each scheduling
    round starts a one-second ``threading.Timer`` (--max-jobs-per-timespan, 100/1s by
    default), and the interpreter waits for the last one before it exits, ~0.5 s after the
    last job. Called by the onsuccess/onerror handlers, once no job is left to schedule."""
    import threading

    for t in threading.enumerate():
        if isinstance(t, threading.Timer):
            t.cancel()
