# Snakemake profile for a SLURM cluster: `snakemake build_3dmm --profile profiles/slurm`.
# Needs the executor plugins pinned in requirements-cluster.txt (`./run.sh setup-cluster`).
# Every rule declares threads, mem_mb and runtime (minutes); tested against SLURM 22.05 with
# snakemake-executor-plugin-slurm 2.8.0 (docs/cluster.md).
executor: slurm
jobs: 50
latency-wait: 60
retries: 1
default-resources:
  mem_mb: 2000
  runtime: 30
  # The partition: left out, jobs go to the cluster's default one (marked `*` in `sinfo -s`).
  # Name another here, or per run: --default-resources slurm_partition=NAME mem_mb=2000 runtime=30
  # slurm_partition: "NAME"
  # The account, on clusters that charge one (your accounts: `sacctmgr -n show assoc
  # user=$USER format=account`, or `sshare -U`). Left out, the plugin warns that it cannot guess
  # one and submits without -A, which clusters without accounting accept. (2.8.0 ignores
  # slurm-no-account, so there is no quieter way to say "none".)
  # slurm_account: "NAME"

# Job status from squeue (it asks slurmctld), not sacct: on clusters without accounting
# (no slurmdbd) sacct fails and Snakemake waits forever. squeue sees a job for MinJobAge
# seconds after it ends (300 by default; `scontrol show config | grep MinJobAge`); when that is
# under 3 x the interval below, the plugin goes back to sacct if it is on PATH.
slurm-status-command: squeue
# Seconds before the first status check (plugin default 40); each check without a finished
# job waits 10 s longer, up to 180 s.
slurm-init-seconds-before-status-checks: 20
