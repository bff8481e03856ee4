# build-3dmm at dataset scale: the source population is generated in shards (independent
# jobs: subject i depends only on (seed, i)), indexed, then the augmented basis is built
# (its 100k augmented models are generated on the fly, never stored).
#   snakemake build_3dmm --cores 2
#   snakemake build_3dmm --profile profiles/slurm     # the same rules on a SLURM cluster

B3 = config["build_3dmm"]
POPULATION = B3["population"]
N_SHARDS = -(-B3["n_heads"] // B3["shard_size"])


rule population_shard:
    input:
        MODEL_DIR,
    output:
        touch(f"{POPULATION}/.shards/{{shard}}.done"),
    params:
        first=lambda wc: int(wc.shard) * B3["shard_size"],
        # the last shard holds the remainder when n_heads is not a multiple of shard_size
        n_subjects=lambda wc: min(B3["shard_size"], B3["n_heads"] - int(wc.shard) * B3["shard_size"]),
        hifihead=HIFIHEAD,
        b3_n_heads=B3["n_heads"],
        b3_seed=B3["seed"],
        b3_resolution=B3["resolution"],
        population=lambda wc, output: str(Path(output[0]).parent.parent),   # POP/.shards/N.done
    log:
        f"logs/population/shard_{{shard}}.log",
    threads: 1
    resources:
        mem_mb=3000,
        runtime=30,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} synth heads --model {input:q} --n {params.b3_n_heads} --seed {params.b3_seed} "
        "--resolution {params.b3_resolution} --first {params.first} --count {params.n_subjects} "
        "--no-index --out {params.population:q} > {log:q} 2>&1"


rule population_index:
    input:
        model=MODEL_DIR,
        shards=expand(f"{POPULATION}/.shards/{{shard}}.done", shard=range(N_SHARDS)),
    output:
        f"{POPULATION}/dataset.json",
    params:
        hifihead=HIFIHEAD,
        b3_n_heads=B3["n_heads"],
        b3_seed=B3["seed"],
        b3_resolution=B3["resolution"],
        population=lambda wc, output: str(Path(output[0]).parent),   # POP/dataset.json
    log:
        "logs/population/index.log",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../envs/hifihead.yaml"
    shell:
        # every subject exists by now: this only checks them and writes the index
        "{params.hifihead} synth heads --model {input.model:q} --n {params.b3_n_heads} --seed {params.b3_seed} "
        "--resolution {params.b3_resolution} --out {params.population:q} > {log:q} 2>&1"


rule build_3dmm:
    input:
        index=rules.population_index.output[0],
        model=MODEL_DIR,
    output:
        basis=directory(B3["out"]),
    params:
        hifihead=HIFIHEAD,
        population=lambda wc, input: str(Path(input.index).parent),
        b3_n_generated=B3["n_generated"],
        b3_seed=B3["seed"],
    log:
        "logs/build_3dmm.log",
    threads: 2
    resources:
        mem_mb=8000,
        runtime=120,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} build-3dmm {params.population:q} --model {input.model:q} --out {output.basis:q} "
        "--n-generated {params.b3_n_generated} --seed {params.b3_seed} > {log:q} 2>&1"


rule combine_basis:
    input:
        augmented=rules.build_3dmm.output.basis,
        model=MODEL_DIR,
    output:
        basis=directory(B3["combined"]),
    params:
        hifihead=HIFIHEAD,
        b3_combined_modes=B3["combined_modes"],
    log:
        "logs/combine_basis.log",
    threads: 1
    resources:
        mem_mb=4000,
        runtime=20,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} model combine {input.augmented:q} --base {input.model:q} --out {output.basis:q} "
        "--max-modes {params.b3_combined_modes} > {log:q} 2>&1"
