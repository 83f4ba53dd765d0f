#!/usr/bin/env bash
# Alternate two checkouts' bench/train_speed.py in one window on one machine (the only way this project compares
# speeds): old, new, new, old, each a fresh process with that checkout first on PYTHONPATH, this venv's Python.
#   bench/alternate.sh OLD_CHECKOUT NEW_CHECKOUT [train_speed.py arguments...]
# e.g. git worktree add ../old 6ee9811 && bench/alternate.sh ../old . --method rl2 --benchmark 4rooms-trivial --minibatches 16
set -euo pipefail
[ $# -ge 2 ] || { sed -n 2,5p "$0"; exit 2; }
py=$(cd "$(dirname "$0")/.." && pwd)/.venv/bin/python
old=$(cd "$1" && pwd); new=$(cd "$2" && pwd); shift 2
run() {
  echo "=== $(git -C "$1" log --oneline -1 | cut -c1-7) $(date +%T) :: $*"
  (cd "$1" && PYTHONPATH="$1" "$py" bench/train_speed.py "${@:2}" | grep -E "policy_sps|batch of")
}
for dir in "$old" "$new" "$new" "$old"; do run "$dir" "$@"; done
