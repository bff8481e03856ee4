#!/usr/bin/env bash
# Run by Snakemake in the new conda environment of envs/hifihead.yaml, in the folder Snakemake
# runs in (the hifihead checkout, as the workflow's relative paths require; HIFIHEAD_ROOT
# overrides it). The same three steps as run.sh's python_env. Snakemake rebuilds the
# environment only when this file or the yaml change: after changing requirements.lock,
# remove .snakemake/conda/.
set -euo pipefail
root=${HIFIHEAD_ROOT:-$PWD}
if [ ! -f "$root/requirements.lock" ] || [ ! -f "$root/pyproject.toml" ]; then
  echo "hifihead.post-deploy.sh: $root is not the hifihead checkout: run snakemake there or set HIFIHEAD_ROOT" >&2
  exit 1
fi
cd "$root"
python -m pip install -q -r requirements.lock -c constraints.txt
python -m pip install -q --no-deps -r requirements-nodeps.txt
python -m pip install -q --no-deps --no-build-isolation -e .
