# fit-init: landmark shape fit + blended UV texture from the selected views, and the albedo
# model's coefficients fitted to the blend (the albedo model: rules/albedo.smk).


rule fit_init:
    input:
        views=rules.select_frames.output.views,
        model=fit_model,
        albedo=ALBEDO_DIR,
    output:
        fit=directory(f"{RESULTS}/{{capture}}/fit-init"),
    params:
        hifihead=HIFIHEAD,
    log:
        f"logs/{{capture}}/fit_init.log",
    # the views' unwraps in two processes (fit-init runs alone in the per-capture DAG)
    threads: 2
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} fit-init {input.views:q} --out {output.fit:q} --model {input.model:q} "
        "--albedo {input.albedo:q} --workers {threads} > {log:q} 2>&1"
