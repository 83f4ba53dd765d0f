#!/usr/bin/env bash
# Issue 14's measurement: the wall time of `make test`'s command at two checkouts, in one window on one machine,
# each run from an empty compilation cache (.pytest_cache removed), in the order new, old, new; prints each wall
# time and new / old (the mean of the two new runs over the old run).
#   bench/suite_time.sh OLD_CHECKOUT NEW_CHECKOUT
# e.g. git worktree add ../old 6ee9811 && bench/suite_time.sh ../old .
# Both run `make test`'s command (lint-imports, then pytest on 2 workers); SERIAL_OLD=1 runs the old one
# serially instead, as `make test` did before the suite used xdist. Stop other jobs first: they share the 2 cores.
set -euo pipefail
[ $# -eq 2 ] || { sed -n 2,8p "$0"; exit 2; }
venv=$(cd "$(dirname "$0")/.." && pwd)/.venv/bin
old=$(cd "$1" && pwd); new=$(cd "$2" && pwd)
wall() {  # wall seconds of a command run in a checkout, from an empty compilation cache
  local dir=$1; shift
  rm -rf "$dir/.pytest_cache"
  local t0; t0=$(date +%s.%N)
  (cd "$dir" && PYTHONPATH="$dir" "$@" >"$dir/.suite_time.log" 2>&1) || { tail -20 "$dir/.suite_time.log"; exit 1; }
  python3 -c "import sys; print(f'{float(sys.argv[2]) - float(sys.argv[1]):.1f}')" "$t0" "$(date +%s.%N)"
}
run_new() { wall "$new" bash -c "'$venv/lint-imports' >/dev/null && '$venv/python' -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder"; }
if [ "${SERIAL_OLD:-0}" = 1 ]; then
  run_old() { wall "$old" "$venv/python" -m pytest -q -p no:xdist; }
else
  run_old() { wall "$old" bash -c "'$venv/lint-imports' >/dev/null && '$venv/python' -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder"; }
fi
echo "new $(git -C "$new" log --oneline -1 | cut -c1-7), old $(git -C "$old" log --oneline -1 | cut -c1-7), $(date -u +%FT%TZ)"
n1=$(run_new); echo "new: ${n1} s"
o=$(run_old); echo "old: ${o} s"
[ "${ONCE:-0}" = 1 ] && { python3 -c "import sys; print(f'new / old = {float(sys.argv[1]) / float(sys.argv[2]):.3f}')" "$n1" "$o"; exit 0; }
n2=$(run_new); echo "new: ${n2} s"
python3 -c "import sys; n1, o, n2 = map(float, sys.argv[1:]); print(f'new / old = {(n1 + n2) / 2 / o:.3f}')" "$n1" "$o" "$n2"
