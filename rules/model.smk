# Morphable-model packages.


def ict_source():
    src = config["model"]["ict_source"]
    if src != "auto":
        return src
    from hifihead.model.ict import locate_source
    return str(locate_source(Path(workflow.basedir)))


rule import_ict:
    input:
        ict_source(),
    output:
        package=directory(MODEL_DIR),
    log:
        "logs/model/import_ict.log",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{HIFIHEAD} model import-ict {input:q} --out {output.package:q} > {log:q} 2>&1"
