# rig: the 52 ARKit blendshapes of the completed head (hifihead rig), from ICT's expression
# shapes. config.yaml rig.method: additive (chosen by scripts/eval_rig.py, see docs/rig.md)
# or deformation-transfer:
#   snakemake results/demo/rig --cores 2

RIG = config.get("rig") or {}


rule rig:
    input:
        head=rules.complete_head.output.head,
        model=MODEL_DIR,
    output:
        rig=directory(f"{RESULTS}/{{capture}}/rig"),
    log:
        f"logs/{{capture}}/rig.log",
    params:
        hifihead=HIFIHEAD,
        method=RIG.get("method", "additive"),
    # one core: hair (its other input is the same complete-head folder) runs on the other
    threads: 1
    resources:
        mem_mb=2000,
        runtime=5,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} rig {input.head:q} --out {output.rig:q} --model {input.model:q} "
        "--method {params.method} > {log:q} 2>&1"
