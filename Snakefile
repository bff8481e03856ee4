# hifihead: RGB-D selfie -> riggable 3D head. One rule file per concern under rules/.
#   snakemake --cores 2                      all configured captures, as far as stages exist
#   snakemake --cores 2 --config results=out a different results folder
# Cluster runs use an executor plugin and a profile, unchanged (see README).

from snakemake.utils import min_version, validate

min_version("9.0")

configfile: "config.yaml"
validate(config, "data_schema/config.schema.json")

include: "rules/common.smk"
include: "rules/model.smk"
include: "rules/synth.smk"
include: "rules/ingest.smk"
include: "rules/select_frames.smk"
include: "rules/albedo.smk"
include: "rules/fit_init.smk"
include: "rules/optimize.smk"
include: "rules/texture.smk"
include: "rules/refine.smk"
include: "rules/head.smk"
include: "rules/rig.smk"
include: "rules/hair.smk"
include: "rules/export.smk"
include: "rules/score.smk"
include: "rules/report.smk"
include: "rules/build_3dmm.smk"


rule all:
    default_target: True
    input:
        MODEL_DIR,
        # every capture's stage folders; the report reads them all, the export is the product
        expand(rules.report.output.report, capture=list(config["captures"])),
        expand(rules.export.output.export, capture=list(config["captures"])),


# the run's end: no job left, so the job-rate limiter's last timer need not hold the exit
onsuccess:
    release_rate_limiter()


onerror:
    release_rate_limiter()
