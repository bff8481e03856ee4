# Morphable-model packages.


rule import_ict:
    input:
        ict_source(),
    output:
        package=directory(MODEL_DIR),
    params:
        hifihead=HIFIHEAD,
    log:
        "logs/model/import_ict.log",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} model import-ict {input:q} --out {output.package:q} > {log:q} 2>&1"
