# build-3dmm at dataset scale: the source population is generated in shards (independent
# jobs: subject i depends only on (seed, i)), indexed, then the augmented basis is built
# (its augmented models are generated on the fly, never stored) and combined with ICT's modes.
#   snakemake build_3dmm --cores 2
#   snakemake build_3dmm --profile profiles/slurm     # the same rules on a SLURM cluster
# The rules are made once per build (rules/common.smk: SHAPE_BUILDS): the full-size default
# (population_shard, population_index, build_3dmm, combine_basis; optimize.model) and the
# demo's small one (the same names + _demo, build_3dmm.demo; the demo capture's model).

for SUFFIX, B in SHAPE_BUILDS.items():

    rule:
        name: f"population_shard{SUFFIX}"
        input:
            MODEL_DIR,
        output:
            touch(f"{B['population']}/.shards/{{shard}}.done"),
        params:
            first=shard_first(B),
            n_subjects=shard_count(B),
            hifihead=HIFIHEAD,
            b3_n_heads=B["n_heads"],
            b3_seed=B["seed"],
            b3_resolution=B["resolution"],
            population=lambda wc, output: str(Path(output[0]).parent.parent),   # POP/.shards/N.done
        log:
            f"logs/population{SUFFIX}/shard_{{shard}}.log",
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

    rule:
        name: f"population_index{SUFFIX}"
        input:
            model=MODEL_DIR,
            shards=expand(f"{B['population']}/.shards/{{shard}}.done", shard=range(B["n_shards"])),
        output:
            f"{B['population']}/dataset.json",
        params:
            hifihead=HIFIHEAD,
            b3_n_heads=B["n_heads"],
            b3_seed=B["seed"],
            b3_resolution=B["resolution"],
            population=lambda wc, output: str(Path(output[0]).parent),   # POP/dataset.json
        log:
            f"logs/population{SUFFIX}/index.log",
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

    rule:
        name: f"build_3dmm{SUFFIX}"
        input:
            index=f"{B['population']}/dataset.json",
            model=MODEL_DIR,
        output:
            basis=directory(B["out"]),
        params:
            hifihead=HIFIHEAD,
            population=lambda wc, input: str(Path(input.index).parent),
            b3_n_generated=B["n_generated"],
            b3_seed=B["seed"],
        log:
            f"logs/build_3dmm{SUFFIX}.log",
        threads: 2
        resources:
            mem_mb=8000,
            runtime=120,
        conda:
            "../envs/hifihead.yaml"
        shell:
            "{params.hifihead} build-3dmm {params.population:q} --model {input.model:q} --out {output.basis:q} "
            "--n-generated {params.b3_n_generated} --seed {params.b3_seed} > {log:q} 2>&1"

    rule:
        name: f"combine_basis{SUFFIX}"
        input:
            augmented=B["out"],
            model=MODEL_DIR,
        output:
            basis=directory(B["combined"]),
        params:
            hifihead=HIFIHEAD,
            b3_combined_modes=B["combined_modes"],
        log:
            f"logs/combine_basis{SUFFIX}.log",
        threads: 1
        resources:
            mem_mb=4000,
            runtime=20,
        conda:
            "../envs/hifihead.yaml"
        shell:
            "{params.hifihead} model combine {input.augmented:q} --base {input.model:q} --out {output.basis:q} "
            "--max-modes {params.b3_combined_modes} > {log:q} 2>&1"
