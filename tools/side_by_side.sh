#!/usr/bin/env bash
# tools/side_by_side.sh OLD NEW N 'COMMAND'
#
# Old and new code measured in one sitting: COMMAND runs in the checkout OLD, then in NEW, N times
# interleaved (so both see the same machine load), each run in a fresh scratch directory $W and
# with the checkout's .venv/bin first on PATH. Prints each run's wall time and the busy
# core-seconds of the whole machine (/proc/stat), then the medians and their ratio new/old.
#
# The demo from nothing, as in the README ("The demo"):
#   tools/side_by_side.sh ../old-checkout . 3 \
#     'MPC_CLONE_CACHE=$W/cache mpc-clone demo --data $W/demo.h5 --tracking-uri sqlite:///$W/m.db'
# The README's test command:
#   tools/side_by_side.sh ../old-checkout . 1 'make test'
set -euo pipefail
if [ $# -ne 4 ]; then
  echo "usage: tools/side_by_side.sh OLD_CHECKOUT NEW_CHECKOUT N 'COMMAND'" >&2
  exit 2
fi
for d in "$1" "$2"; do
  [ -d "$d" ] || { echo "side_by_side: no checkout at $d" >&2; exit 2; }
done
old=$(cd "$1" && pwd); new=$(cd "$2" && pwd); n=$3; cmd=$4
for d in "$old" "$new"; do
  [ -x "$d/.venv/bin/python" ] || { echo "side_by_side: $d has no .venv (run make setup there)" >&2; exit 2; }
done
case $n in '' | *[!0-9]* | 0) echo "side_by_side: N must be a positive integer, got '$n'" >&2; exit 2 ;; esac
busy() { awk '/^cpu /{print $2+$3+$4+$7+$8}' /proc/stat; }
hz=$(getconf CLK_TCK)
results=$(mktemp)
for i in $(seq 1 "$n"); do
  for side in old new; do
    dir=$old; [ $side = new ] && dir=$new
    W=$(mktemp -d)
    b0=$(busy); t0=$(date +%s.%N)
    rc=0
    (cd "$dir" && PATH="$dir/.venv/bin:$PATH" W=$W bash -c "$cmd") > "$W/log.txt" 2>&1 || rc=$?
    t1=$(date +%s.%N); b1=$(busy)
    wall=$(python3 -c "print(f'{$t1 - $t0:.1f}')")
    cores=$(python3 -c "print(f'{($b1 - $b0) / $hz:.0f}')")
    echo "$side run $i: exit $rc, wall $wall s, busy $cores core-s (log $W/log.txt)"
    echo "$side $wall" >> "$results"
  done
done
python3 - "$results" <<'EOF'
import statistics, sys
walls = {"old": [], "new": []}
for line in open(sys.argv[1]):
    side, wall = line.split()
    walls[side].append(float(wall))
old, new = (statistics.median(walls[k]) for k in ("old", "new"))
pairs = " / ".join(f"{b / a:.2f}" if a else "-" for a, b in zip(walls["old"], walls["new"]))
ratio = f"{new / old:.2f}" if old else "-"
print(f"median wall: old {old:.1f} s, new {new:.1f} s, new/old {ratio} (per pair {pairs})")
EOF
