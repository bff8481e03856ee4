# Head completion (hifihead model build-head, hifihead complete-head, hifihead head-textures):
# the head model (plain PCA over regions B u C) from the albedo population's full heads
# (config.yaml: head), then per capture the full head with eyes and teeth from optimize (so
# that the rig and the hair run beside regional-fit and refine-maps), and its UV tiles from
# the face maps.
#   snakemake --cores 2 models/head

HEAD = config.get("head", {}) or {}
HEAD_MODEL_DIR = HEAD.get("out", "models/head")


rule head_model:
    input:
        model=MODEL_DIR,
        index=rules.albedo_population_index.output[0],
    output:
        model=directory(HEAD_MODEL_DIR),
    params:
        population=lambda wc, input: str(Path(input.index).parent),
        resolution=HEAD.get("template_resolution", 512),
        seed=HEAD.get("seed", 0),
        hifihead=HIFIHEAD,
    log:
        "logs/head/head_model.log",
    # 50 meshes x 5k vertices and six template tiles: ~1 s, 0.4 GB
    threads: 1
    resources:
        mem_mb=1500,
        runtime=10,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} model build-head {params.population:q} --out {output.model:q} --model {input.model:q} "
        "--template-resolution {params.resolution} --seed {params.seed} > {log:q} 2>&1"


rule complete_head:
    input:
        views=rules.select_frames.output.views,
        optimize=rules.optimize.output.fit,
        model=MODEL_DIR,
        head_model=HEAD_MODEL_DIR,
    output:
        head=directory(f"{RESULTS}/{{capture}}/head"),
    params:
        ridge=HEAD.get("ridge", 3.0),
        back_weight=HEAD.get("back_weight", 0.0),
        hifihead=HIFIHEAD,
    log:
        f"logs/{{capture}}/complete_head.log",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=5,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} complete-head {input.views:q} {input.optimize:q} --out {output.head:q} "
        "--model {input.model:q} --head-model {input.head_model:q} --ridge {params.ridge} "
        "--back-weight {params.back_weight} > {log:q} 2>&1"


rule head_textures:
    input:
        head=rules.complete_head.output.head,
        maps=rules.refine_maps.output.maps,
        model=MODEL_DIR,
        head_model=HEAD_MODEL_DIR,
    output:
        textures=directory(f"{RESULTS}/{{capture}}/head-textures"),
    params:
        hifihead=HIFIHEAD,
    log:
        f"logs/{{capture}}/head_textures.log",
    # the tiles at the face maps' size, the seam match and PNG writes: ~0.5 s
    threads: 1
    resources:
        mem_mb=1500,
        runtime=5,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} head-textures {input.head:q} {input.maps:q} --out {output.textures:q} "
        "--model {input.model:q} --head-model {input.head_model:q} > {log:q} 2>&1"
