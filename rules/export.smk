# export: the rigged head as head.glb (glTF 2.0, morph targets), head.obj/.mtl, head.json and
# the three.js viewer (hifihead export), from the rig folder, the head's textures and the hair.

rule export:
    input:
        rig=rules.rig.output.rig,
        textures=rules.head_textures.output.textures,
        hair=rules.hair.output.hair,
        model=MODEL_DIR,
    output:
        export=directory(f"{RESULTS}/{{capture}}/export"),
    log:
        f"logs/{{capture}}/export.log",
    params:
        hifihead=HIFIHEAD,
    threads: 1
    resources:
        mem_mb=1500,
        runtime=5,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} export {input.rig:q} --textures {input.textures:q} --hair {input.hair:q} --out {output.export:q} --model {input.model:q} "
        "> {log:q} 2>&1"
