# refine-maps: pix2pix-style detail synthesis on the regional fit's maps (docs/refine.md).
# The networks (config.yaml: refine_maps) train on a synthetic population of their own
# (seed apart from the bases' population, so that the regional fit of a training head is as
# imperfect as on a new capture), generated in shards, then 'hifihead model train-refine'
# with a wall-clock budget; Snakemake keeps the trained folder until its inputs change.
#   snakemake --cores 2 models/refine

RM = config["refine_maps"]
REFINE_POPULATION = RM["population"]
REFINE_DIR = RM["networks"]
REFINE_SHARDS = -(-RM["n_heads"] // RM["shard_size"])


rule refine_population_shard:
    input:
        MODEL_DIR,
    output:
        touch(f"{REFINE_POPULATION}/.shards/{{shard}}.done"),
    params:
        first=lambda wc: int(wc.shard) * RM["shard_size"],
        n=lambda wc: min(RM["shard_size"], RM["n_heads"] - int(wc.shard) * RM["shard_size"]),
        n_heads=RM["n_heads"],
        seed=RM["seed"],
        resolution=RM["resolution"],
        out=lambda wc, output: str(Path(output[0]).parent.parent),
        hifihead=HIFIHEAD,
    log:
        "logs/refine/population_shard_{shard}.log",
    # ~3 s and ~12 MB per head at 1024 px
    threads: 1
    resources:
        mem_mb=2000,
        runtime=20,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} synth heads --model {input:q} --n {params.n_heads} --seed {params.seed} "
        "--resolution {params.resolution} --first {params.first} --count {params.n} "
        "--no-index --out {params.out:q} > {log:q} 2>&1"


rule refine_population_index:
    input:
        model=MODEL_DIR,
        shards=expand(f"{REFINE_POPULATION}/.shards/{{shard}}.done", shard=range(REFINE_SHARDS)),
    output:
        f"{REFINE_POPULATION}/dataset.json",
    params:
        n_heads=RM["n_heads"],
        seed=RM["seed"],
        resolution=RM["resolution"],
        out=lambda wc, output: str(Path(output[0]).parent),
        hifihead=HIFIHEAD,
    log:
        "logs/refine/population_index.log",
    threads: 1
    resources:
        mem_mb=3000,
        runtime=10,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} synth heads --model {input.model:q} --n {params.n_heads} --seed {params.seed} "
        "--resolution {params.resolution} --out {params.out:q} > {log:q} 2>&1"


rule train_refine:
    input:
        index=rules.refine_population_index.output[0],
        bases=rules.texture_bases.output.bases,
    output:
        networks=directory(REFINE_DIR),
    log:
        "logs/refine/train_refine.log",
    params:
        population=lambda wc, input: str(Path(input.index).parent),
        budget_s=RM["budget_s"],
        seed=RM["seed"],
        steps=f"--steps {RM['steps']}" if RM.get("steps") else "",
        calibration_heads=RM.get("calibration_heads", 48),
        hifihead=HIFIHEAD,
    # a cache of 32 heads' maps (float16) + the patch bank + the bases' fit
    threads: 1
    resources:
        mem_mb=lambda wc: 2000 + 32 * RM["resolution"] ** 2 * 12 // 2**20,
        runtime=lambda wc: int(RM["budget_s"] / 60) + 15 + RM.get("calibration_heads", 48) // 10,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} model train-refine {params.population:q} --bases {input.bases:q} --out {output.networks:q} "
        "--budget-s {params.budget_s} --seed {params.seed} --threads {threads} {params.steps} "
        "--calibration-heads {params.calibration_heads} --quiet > {log:q} 2>&1"


rule refine_maps:
    input:
        regional=rules.regional_fit.output.fit,
        networks=REFINE_DIR,
    output:
        maps=directory(f"{RESULTS}/{{capture}}/refine-maps"),
    params:
        tile=RM.get("tile", 544),
        overlap=RM.get("overlap", 32),
        device=RM.get("device", "auto"),
        hifihead=HIFIHEAD,
    log:
        "logs/{capture}/refine_maps.log",
    # one core: on the demo two BLAS threads took the same wall time (2.1 s) for more CPU, and
    # one core lets it run beside the hair and the rig
    threads: 1
    resources:
        mem_mb=3000,
        runtime=10,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} refine-maps {input.regional:q} --out {output.maps:q} --networks {input.networks:q} "
        "--tile {params.tile} --overlap {params.overlap} --threads {threads} --device {params.device} > {log:q} 2>&1"
