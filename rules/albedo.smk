# The global PCA albedo model of fit-init and optimize: a synthetic population of its own
# (config.yaml: albedo), generated in shards (subject i depends only on (seed, i)), indexed,
# then 'hifihead model build-albedo' (n_heads maps -> n_heads - 1 modes, one std each).
#   snakemake --cores 2 models/albedo

ALB = config["albedo"]
ALBEDO_POPULATION = ALB["population"]
ALBEDO_DIR = ALB["out"]
ALBEDO_SHARDS = -(-ALB["n_heads"] // ALB["shard_size"])


rule albedo_population_shard:
    input:
        MODEL_DIR,
    output:
        touch(f"{ALBEDO_POPULATION}/.shards/{{shard}}.done"),
    params:
        first=lambda wc: int(wc.shard) * ALB["shard_size"],
        n=lambda wc: min(ALB["shard_size"], ALB["n_heads"] - int(wc.shard) * ALB["shard_size"]),
        hifihead=HIFIHEAD,
        alb_n_heads=ALB["n_heads"],
        alb_seed=ALB["seed"],
        alb_resolution=ALB["resolution"],
        albedo_population=lambda wc, output: str(Path(output[0]).parent.parent),   # POP/.shards/N.done
    log:
        "logs/albedo/population_shard_{shard}.log",
    # ~0.4 s and ~3 MB per head at 512 px, 0.55 GB peak
    threads: 1
    resources:
        mem_mb=1500,
        runtime=15,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} synth heads --model {input:q} --n {params.alb_n_heads} --seed {params.alb_seed} "
        "--resolution {params.alb_resolution} --first {params.first} --count {params.n} "
        "--no-index --out {params.albedo_population:q} > {log:q} 2>&1"


rule albedo_population_index:
    input:
        model=MODEL_DIR,
        shards=expand(f"{ALBEDO_POPULATION}/.shards/{{shard}}.done", shard=range(ALBEDO_SHARDS)),
    output:
        f"{ALBEDO_POPULATION}/dataset.json",
    params:
        hifihead=HIFIHEAD,
        alb_n_heads=ALB["n_heads"],
        alb_seed=ALB["seed"],
        alb_resolution=ALB["resolution"],
        albedo_population=lambda wc, output: str(Path(output[0]).parent),   # POP/dataset.json
    log:
        "logs/albedo/population_index.log",
    threads: 1
    resources:
        mem_mb=1500,
        runtime=10,
    conda:
        "../envs/hifihead.yaml"
    shell:
        # every subject exists by now: this only checks them and writes the index
        "{params.hifihead} synth heads --model {input.model:q} --n {params.alb_n_heads} --seed {params.alb_seed} "
        "--resolution {params.alb_resolution} --out {params.albedo_population:q} > {log:q} 2>&1"


rule build_albedo:
    input:
        index=rules.albedo_population_index.output[0],
    output:
        model=directory(ALBEDO_DIR),
    params:
        hifihead=HIFIHEAD,
        albedo_population=lambda wc, input: str(Path(input.index).parent),
        alb_resolution=ALB["resolution"],
    log:
        "logs/albedo/build_albedo.log",
    # the data matrix and the basis: 2 x n_heads x R^2 x 3 float32 (50 heads at 512: 0.3 GB)
    threads: 1
    resources:
        mem_mb=lambda wc: 1000 + 2 * ALB["n_heads"] * ALB["resolution"] ** 2 * 12 // 2**20,
        runtime=15,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} model build-albedo {params.albedo_population:q} --out {output.model:q} "
        "--resolution {params.alb_resolution} > {log:q} 2>&1"
