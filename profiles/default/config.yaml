# Snakemake reads this workflow profile on every run (its default --workflow-profile; a
# --profile given on the command line, e.g. profiles/slurm, is read as well).
#
# The greedy scheduler: the default ILP one starts a CBC solver process before every job,
# ~25 ms each on a 2-core laptop (a chain of 12 trivial jobs: 3.1 -> 2.8 s), for a choice
# this workflow's few ready jobs do not need (docs/benchmarks.md).
scheduler: greedy
