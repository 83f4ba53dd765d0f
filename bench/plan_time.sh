#!/usr/bin/env bash
# Issue 22 (step 22) §4: the tiny plan end to end, `make reproduce PRESET=tiny`'s command (one notebook at a time:
# Snakemake --cores 2 with 2 threads a job; the old scheduler's --jobs 1), at two checkouts in one window on one
# machine, each in a fresh `git worktree` (no results, runs or records) and from an empty JAX compilation cache;
# order new, old (REPEAT=1: new, old, new). Prints each wall time and new / old.
#   bench/plan_time.sh OLD_COMMIT NEW_COMMIT
# e.g. bench/plan_time.sh 60c9360 HEAD   (60c9360: the last commit with the home-made scheduler)
# Stop other jobs first: they share the 2 cores. The generated benchmarks' cache ($ULEE_DATA_DIR) is shared: it
# is deterministic and warmed by the first run's generation, so generate it first (bench/generate_benchmarks.py).
set -euo pipefail
[ $# -eq 2 ] || { sed -n 2,9p "$0"; exit 2; }
repo=$(cd "$(dirname "$0")/.." && pwd)
py=$repo/.venv/bin/python
work=$(mktemp -d -t plan-time.XXXX)  # under $TMPDIR (default /tmp)
wall() {  # wall seconds of the tiny plan at a commit, in a fresh worktree, from an empty compilation cache
  local commit=$1 dir=$work/$2-$3
  git -C "$repo" worktree add --detach -q "$dir" "$commit"
  local t0; t0=$(date +%s.%N)
  (cd "$dir" && PYTHONPATH="$dir" JAX_COMPILATION_CACHE_DIR="$dir/.jax-cache" PYTHONHASHSEED=0 \
    "$py" -m ulee_core.pipeline --preset tiny --jobs 1 >"$dir.log" 2>&1) || { tail -20 "$dir.log"; exit 1; }
  python3 -c "import sys; print(f'{float(sys.argv[2]) - float(sys.argv[1]):.1f}')" "$t0" "$(date +%s.%N)"
  git -C "$repo" worktree remove --force "$dir"
}
echo "new $(git -C "$repo" rev-parse --short "$2"), old $(git -C "$repo" rev-parse --short "$1"), $(date -u +%FT%TZ), logs in $(basename "$work") under \$TMPDIR"
n1=$(wall "$2" new 1); echo "new: ${n1} s"
o=$(wall "$1" old 1); echo "old: ${o} s"
if [ "${REPEAT:-0}" = 1 ]; then
  n2=$(wall "$2" new 2); echo "new: ${n2} s"
  python3 -c "import sys; n = (float(sys.argv[1]) + float(sys.argv[2])) / 2; print(f'new / old = {n / float(sys.argv[3]):.3f}')" "$n1" "$n2" "$o"
else
  python3 -c "import sys; print(f'new / old = {float(sys.argv[1]) / float(sys.argv[2]):.3f}')" "$n1" "$o"
fi
