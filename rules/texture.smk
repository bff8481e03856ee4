# Regional pyramid bases and the regional fit (the paper's "Facial Reflectance Synthesis"):
# a synthetic population of its own (config.yaml: texture), generated in shards (subject i
# depends only on (seed, i)), indexed, then 'hifihead model build-texture-bases'; per capture
# 'hifihead regional-fit' of the selected views with optimize's shape, poses and lighting.
#   snakemake --cores 2 models/texture
#   snakemake --cores 2 results/demo/regional-fit

TEX = config["texture"]
TEXTURE_POPULATION = TEX["population"]
TEXTURE_DIR = TEX["out"]
TEXTURE_SHARDS = -(-TEX["n_heads"] // TEX["shard_size"])


rule texture_population_shard:
    input:
        MODEL_DIR,
    output:
        touch(f"{TEXTURE_POPULATION}/.shards/{{shard}}.done"),
    params:
        population=lambda wc, output: Path(output[0]).parent.parent,
        n_heads=TEX["n_heads"],
        seed=TEX["seed"],
        resolution=TEX["hi"],
        first=lambda wc: int(wc.shard) * TEX["shard_size"],
        n=lambda wc: min(TEX["shard_size"], TEX["n_heads"] - int(wc.shard) * TEX["shard_size"]),
        hifihead=HIFIHEAD,
    log:
        "logs/texture/population_shard_{shard}.log",
    # ~1 s per head at 1024 px, ~4 s at 2048 (1.4 GB peak at 2048)
    threads: 1
    resources:
        mem_mb=lambda wc: 800 + TEX["hi"] ** 2 * 150 // 2**20,
        runtime=30,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} synth heads --model {input:q} --n {params.n_heads} --seed {params.seed} "
        "--resolution {params.resolution} --first {params.first} --count {params.n} "
        "--no-index --out {params.population:q} > {log:q} 2>&1"


rule texture_population_index:
    input:
        model=MODEL_DIR,
        shards=expand(f"{TEXTURE_POPULATION}/.shards/{{shard}}.done", shard=range(TEXTURE_SHARDS)),
    output:
        f"{TEXTURE_POPULATION}/dataset.json",
    params:
        population=lambda wc, output: Path(output[0]).parent,
        n_heads=TEX["n_heads"],
        seed=TEX["seed"],
        resolution=TEX["hi"],
        hifihead=HIFIHEAD,
    log:
        "logs/texture/population_index.log",
    threads: 1
    resources:
        mem_mb=1500,
        runtime=10,
    conda:
        "../envs/hifihead.yaml"
    shell:
        # every subject exists by now: this only checks them and writes the index
        "{params.hifihead} synth heads --model {input.model:q} --n {params.n_heads} --seed {params.seed} "
        "--resolution {params.resolution} --out {params.population:q} > {log:q} 2>&1"


rule texture_bases:
    input:
        index=rules.texture_population_index.output[0],
        model=MODEL_DIR,
    output:
        bases=directory(TEXTURE_DIR),
    params:
        population=lambda wc, input: Path(input.index).parent,
        lo=TEX["lo"],
        hi=TEX["hi"],
        components=TEX["components"],
        hifihead=HIFIHEAD,
    log:
        "logs/texture/texture_bases.log",
    # streamed: one 256 MB chunk of all heads + one head's maps (1.4 GB peak for 40 heads at
    # 2048, independent of the head count); scratch disk 2 bytes x heads x 6.4 values per hi texel
    threads: 1
    resources:
        mem_mb=lambda wc: 900 + TEX["hi"] ** 2 * 120 // 2**20,
        runtime=60,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} model build-texture-bases {params.population:q} --out {output.bases:q} "
        "--model {input.model:q} --lo {params.lo} --hi {params.hi} --components {params.components} > {log:q} 2>&1"


rule regional_fit:
    input:
        views=rules.select_frames.output.views,
        optimize=rules.optimize.output.fit,
        bases=TEXTURE_DIR,
        model=fit_model,
    output:
        fit=directory(f"{RESULTS}/{{capture}}/regional-fit"),
    params:
        hi=TEX["hi"],
        hifihead=HIFIHEAD,
    log:
        f"logs/{{capture}}/regional_fit.log",
    threads: 1
    resources:
        mem_mb=lambda wc: 1200 + TEX["hi"] ** 2 * 150 // 2**20,
        runtime=10,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} regional-fit {input.views:q} {input.optimize:q} --out {output.fit:q} "
        "--bases {input.bases:q} --model {input.model:q} --hi {params.hi} > {log:q} 2>&1"
