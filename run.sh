#!/usr/bin/env bash
# Set up everything hifihead needs on this machine, then run the main job or the tests.
#   ./run.sh demo    set up, then run the Snakemake DAG on the demo capture
#   ./run.sh test    set up, then run the whole test suite
#   ./run.sh setup   set up only
#   ./run.sh setup-cluster   set up, plus the SLURM executor plugins (requirements-cluster.txt)
# Idempotent: each step is skipped when its result is already in place.
set -euo pipefail
cd "$(dirname "$0")"
ROOT=$PWD
VENV=${HIFIHEAD_VENV:-$ROOT/.venv}
PY=${HIFIHEAD_PYTHON:-python3.11}

log() { printf '[run.sh] %s\n' "$*" >&2; }

# A run that was killed (SIGKILL, power loss, closed laptop) leaves Snakemake's lock in
# .snakemake/locks and the next run stops at it. No snakemake of this folder alive on this
# machine: the lock is stale, remove it (what `snakemake --unlock` is for) and go on. One alive:
# say which and stop. Jobs it had started rerun (--rerun-incomplete below): every stage writes
# its outputs atomically, so an "incomplete" output is a complete old one or none.
stale_lock() {
  compgen -G ".snakemake/locks/*.lock" >/dev/null || return 0
  local p alive=() jobs=()
  for p in /proc/[0-9]*; do
    [ "$(readlink "$p/cwd" 2>/dev/null)" = "$ROOT" ] || continue
    case "$(tr '\0' '\n' < "$p/cmdline" 2>/dev/null | head -n 2 | sed 's|.*/||' | tr '\n' ' ')" in
      snakemake\ *|*\ snakemake\ ) alive+=("${p#/proc/}") ;;
      hifihead\ *|*\ hifihead\ ) jobs+=("${p#/proc/}") ;;
    esac
  done
  if [ ${#alive[@]} -gt 0 ]; then
    log "snakemake is already running in $ROOT (pid ${alive[*]}): wait for it, or stop it (kill ${alive[*]}) and run ./run.sh demo again"
    exit 1
  fi
  log "an earlier run was interrupted and left Snakemake's lock; no snakemake runs here, so removing it (snakemake --unlock)"
  [ ${#jobs[@]} -eq 0 ] || log "jobs of that run still running (pid ${jobs[*]}) finish on their own; to stop them: kill ${jobs[*]}"
  PATH="$VENV/bin:$PATH" snakemake --unlock --quiet >/dev/null 2>&1
}

# 1. System packages (Debian): open3d needs libusb at import, OpenCV and Open3D need libGL/libgomp;
#    the export's viewer and its checks need node/npm (three.js, glTF validator) and chromium.
system_packages() {
  local need=() pkg
  for pkg in libusb-1.0-0 libgomp1 libgl1 xz-utils curl ca-certificates; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need+=("$pkg")
  done
  # by command: a node from elsewhere (e.g. NodeSource's nodejs, which bundles npm) will do
  for pkg in nodejs:node npm:npm chromium:chromium; do
    command -v "${pkg#*:}" >/dev/null || need+=("${pkg%%:*}")
  done
  [ ${#need[@]} -eq 0 ] && return
  command -v apt-get >/dev/null || { log "missing system packages ${need[*]} and no apt-get: install them"; exit 1; }
  local sudo=""; [ "$(id -u)" -eq 0 ] || sudo="sudo"
  log "installing system packages: ${need[*]}"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
}

# 2. Python environment: pinned packages from requirements.lock, torch held at the CPU build.
python_env() {
  command -v "$PY" >/dev/null || PY=python3
  local stamp="$VENV/.hifihead-stamp" want
  want=$(cat requirements.lock requirements-nodeps.txt constraints.txt pyproject.toml | sha256sum | cut -c1-16)
  if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && [ -x "$VENV/bin/hifihead" ]; then return; fi
  log "creating the Python environment in $VENV (a few minutes the first time)"
  [ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --upgrade pip
  "$VENV/bin/python" -m pip install -q -r requirements.lock -c constraints.txt
  "$VENV/bin/python" -m pip install -q --no-deps -r requirements-nodeps.txt
  "$VENV/bin/python" -m pip install -q --no-deps --no-build-isolation -e .
  echo "$want" > "$stamp"
}

# 3. ICT-FaceKit: $HIFIHEAD_ICT_FACEKIT, else ../shared/data, else downloaded from GitHub
#    (the workflow imports it into models/ict; see `hifihead model fetch-ict --help`).
ict_facekit() {
  "$VENV/bin/hifihead" model fetch-ict --download-dir "$ROOT/data/downloads" >/dev/null
}

# 4. Cluster runs: the executor plugins, held to the pins of the environment (the tests use
#    them against a throw-away single-node SLURM, see tests/test_slurm.py).
cluster_env() {
  local stamp="$VENV/.hifihead-cluster-stamp" want
  want=$(cat requirements-cluster.txt requirements.lock constraints.txt | sha256sum | cut -c1-16)
  if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then return; fi
  log "installing the SLURM executor plugins"
  "$VENV/bin/python" -m pip install -q -r requirements-cluster.txt -c constraints.txt -c requirements.lock
  echo "$want" > "$stamp"
}

# 5. npm packages (package-lock.json): three.js for the exported viewer, gltf-validator and
#    puppeteer-core for the export's tests; skipped when node_modules matches the lock.
node_env() {
  local stamp="$ROOT/node_modules/.hifihead-stamp" want
  [ -f package-lock.json ] || { log "no package-lock.json: skipping the npm packages"; return 0; }
  want=$(sha256sum package-lock.json | cut -c1-16)
  if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then return; fi
  log "installing npm packages (npm ci)"
  npm ci --no-audit --no-fund --loglevel=error >/dev/null
  echo "$want" > "$stamp"
}

# 6. The project's own modules byte-compiled, as pip does for a regular install (an editable one
#    leaves it to the first import, which a Python run with PYTHONDONTWRITEBYTECODE never does:
#    each stage would compile its modules again, ~0.08 s); up-to-date files are skipped.
bytecode() {
  [ -d "$ROOT/tools/hifihead" ] || return 0
  "$VENV/bin/python" -m compileall -q -j 0 "$ROOT/tools/hifihead" >/dev/null
}

setup() { system_packages; python_env; ict_facekit; node_env; bytecode; }

case "${1:-}" in
  setup) setup ;;
  setup-cluster) setup; cluster_env ;;
  demo)  setup; stale_lock; shift; PATH="$VENV/bin:$PATH" snakemake --cores 2 --rerun-incomplete "$@" ;;
  test)  setup; cluster_env; shift; PATH="$VENV/bin:$PATH" python -m pytest -q "$@" ;;
  *) echo "usage: ./run.sh demo|test|setup|setup-cluster [extra args for snakemake or pytest]" >&2; exit 2 ;;
esac
