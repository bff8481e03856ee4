# optimize: multiview RGB-D optimisation of identity, albedo, per-view lighting and poses
# (hifihead optimize), from the selected views and fit-init. config.yaml: optimize (model =
# the shape basis: the ICT package, or the augmented basis from build-3dmm; every other key
# is a setting of hifihead/fitting/settings.py, passed as --set KEY=VALUE).

import json
import shlex

OPT = config.get("optimize", {}) or {}


def _optimize_sets(d, prefix=""):
    """The optimize: mapping as --set KEY=VALUE options (values as JSON, which YAML reads)."""
    out = []
    for k, v in d.items():
        if not prefix and k == "model":
            continue
        if isinstance(v, dict) and k != "depth_clip_mm2":
            out += _optimize_sets(v, f"{prefix}{k}.")
        else:
            out.append("--set " + shlex.quote(f"{prefix}{k}={json.dumps(v)}"))
    return out


rule optimize:
    input:
        views=rules.select_frames.output.views,
        init=rules.fit_init.output.fit,
        model=FIT_MODEL,
        albedo=ALBEDO_DIR,
    output:
        fit=directory(f"{RESULTS}/{{capture}}/optimize"),
    log:
        f"logs/{{capture}}/optimize.log",
    params:
        sets=" ".join(_optimize_sets(OPT)),
    threads: 1
    resources:
        mem_mb=3000,
        runtime=20,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{HIFIHEAD} optimize {input.views:q} {input.init:q} --out {output.fit:q} --model {input.model:q} "
        "--albedo {input.albedo:q} {params.sets} --quiet > {log:q} 2>&1"
