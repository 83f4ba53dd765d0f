#!/usr/bin/env bash
# The GPU check, for the few minutes a GPU machine is lent: builds a virtual environment from
# environment-cuda12.lock (the package index is all it needs), prints the devices, runs the smoke test (every
# method, tiny; 1 vs N devices where there are several), times one paper-preset batch of RL2 and ULEE and the
# exploration protocol at 16,384 environments x 20 episodes (bench/gpu_check.py), and prints one summary line last.
#
#   bench/gpu_check.sh [--quick] [--tiny] [--venv DIR] [--lock FILE]
#
# --quick: 1,024-step lifetimes for the paper batches; --tiny: tiny sizes everywhere (the CPU dry run:
# JAX_PLATFORMS=cpu bench/gpu_check.sh --tiny --venv .venv --lock environment.lock). A venv that is already
# built from the same lock file is reused.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=.venv-gpu
LOCK=environment-cuda12.lock
ARGS=()
while [ $# -gt 0 ]; do
  case "$1" in
    --venv) VENV="$2"; shift 2 ;;
    --lock) LOCK="$2"; shift 2 ;;
    --quick|--tiny) ARGS+=("$1"); shift ;;
    -h|--help) sed -n '2,11p' "$0"; exit 0 ;;
    *) echo "error: unknown option $1 (allowed: --quick --tiny --venv DIR --lock FILE)" >&2; exit 2 ;;
  esac
done
[ -f "$LOCK" ] || { echo "error: no lock file $LOCK" >&2; exit 2; }
t0=$(date +%s)
if [ ! -f "$VENV/.gpu_check-$(sha256sum "$LOCK" | cut -c1-16)" ] && [ ! -f "$VENV/.installed" ]; then
  echo "[gpu_check] building $VENV from $LOCK"
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install --quiet --require-hashes --no-deps -r "$LOCK"
  touch "$VENV/.gpu_check-$(sha256sum "$LOCK" | cut -c1-16)"
fi
echo "[gpu_check] environment ready in $(( $(date +%s) - t0 ))s: $("$VENV/bin/python" --version)"
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
# peak memory as used, not as reserved up front; the repository importable without installing it
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
exec "$VENV/bin/python" bench/gpu_check.py "${ARGS[@]}"
