# Snakemake profile for a SLURM cluster: `snakemake build_3dmm --profile profiles/slurm`.
# Needs the executor plugin next to snakemake: pip install snakemake-executor-plugin-slurm
# Each rule declares threads, mem_mb and runtime (minutes); set your partition/account here.
executor: slurm
jobs: 50
latency-wait: 60
retries: 1
default-resources:
  slurm_partition: "cpu"
  slurm_account: ""
  mem_mb: 2000
  runtime: 30
