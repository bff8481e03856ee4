# Conda environment for `snakemake --sdm conda`: Python 3.11 plus the project's pinned
# packages and the project itself, installed from this checkout.
name: hifihead
channels:
  - conda-forge
  - nodefaults
dependencies:
  - python=3.11
  - pip
  - pip:
      - --constraint ../constraints.txt
      - -r ../requirements.lock
      - -e ..
