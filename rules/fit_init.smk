# fit-init: landmark shape fit + blended UV texture from the selected views.
# (The albedo model joins once a population is configured for it; without it fit-init
# blends the texture and skips the albedo coefficients.)


rule fit_init:
    input:
        views=rules.select_frames.output.views,
        model=MODEL_DIR,
    output:
        fit=directory(f"{RESULTS}/{{capture}}/fit-init"),
    log:
        f"logs/{{capture}}/fit_init.log",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{HIFIHEAD} fit-init {input.views:q} --out {output.fit:q} --model {input.model:q} > {log:q} 2>&1"
