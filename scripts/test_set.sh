#!/bin/bash
# Scores guidances on the test set of issue 12 (reported only; never trained on or selected
# by): the bundled validation arena (20 runs) and 20 generated arenas, seeds 1000000..1000019
# (5 runs each). Writes OUT/<name>.arena.json and OUT/<name>.generated.json.
#
#   scripts/test_set.sh OUT apf trained runs/seed1/best/manifest.json ...
set -euo pipefail
case "${1:-}" in -h|--help|"") sed -n '2,6p' "$0"; [ -n "${1:-}" ]; exit ;; esac
out=$1
shift
mkdir -p "$out"
sar=${SAR:-target/release/sar}
for g in "$@"; do
  name=$(echo "$g" | sed 's|/best/manifest.json||; s|/manifest.json||; s|.*/||')
  echo "== $g"
  "$sar" validate --guidance "$g" --runs 20 --json "$out/$name.arena.json" | tail -1
  "$sar" validate --guidance "$g" --generated 20 --seed 1000000 --runs 5 \
    --json "$out/$name.generated.json" | tail -3
done
