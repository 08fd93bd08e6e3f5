#!/usr/bin/env bash
# Runs the conformance suite's PX4 cases N times, each on a fresh PX4 v1.16 SIH start, and
# reports each case's pass rate and the spread (min, median, max) of every quantity it
# measured: take-off height by PX4's estimate and by its ground truth, corner errors,
# mode-change delays (the `MEASURE` lines of tests/tests/integration/conformance.rs).
#
#   scripts/px4_conformance.sh [N] [--write] [--stand-in]
#
# N: rounds (default 5). In a round the ground-station case flies first, alone, then the
# MAVSDK and bridge cases at once (PX4 instances 0, 2 and 3).
# PX4_SIH must name the PX4 build directory (../shared/px4/README.md). --write also puts the
# table into docs/px4.md between its `px4_conformance` markers. Logs: $OUT_DIR (default
# target/px4-conformance), one per round. --stand-in runs the same cases on the stand-in
# instead, round r with SITL_SEED=r (its estimate's errors), no PX4 needed; --write puts
# that table between the `standin_conformance` markers.
set -euo pipefail

case "${1:-}" in -h|--help) sed -n '2,15p' "$0"; exit 0 ;; esac
rounds=5 write=0 backend=px4
for a in "$@"; do
  case "$a" in
    --write) write=1 ;;
    --stand-in) backend=the_stand_in ;;
    *[!0-9]*|'') echo "px4_conformance.sh: unknown argument $a" >&2; exit 2 ;;
    *) rounds=$a ;;
  esac
done
[ "$rounds" -ge 1 ] || { echo "px4_conformance.sh: N must be at least 1" >&2; exit 2; }
if [ "$backend" = px4 ]; then
  : "${PX4_SIH:?set PX4_SIH to a PX4 v1.16 build directory (build/px4_sitl_default)}"
  export PX4_SIH
fi

root=$(cd "$(dirname "$0")/.." && pwd)
out=${OUT_DIR:-$root/target/${backend//_/-}-conformance}
mkdir -p "$out"
cd "$root"
cargo test -p e2e --test integration --no-run -q 2>&1 | tail -3
start=$(date +%s)
for r in $(seq "$rounds"); do
  log=$out/round-$r.log
  # Each case starts its own PX4 (--fresh) and stops it when done.
  # --show-output: the passing cases' MEASURE lines, after the results (not interleaved).
  # The ground station flies alone: every PX4 instance's GCS link sends to 14550, and three
  # vehicles' streams there left pymavlink behind the vehicle (its landing timed out).
  if [ "$backend" = px4 ]; then
    { cargo test -p e2e --test integration gcs_sequence_on_px4 -- --show-output || true
      cargo test -p e2e --test integration _on_px4 -- --skip gcs_sequence_on_px4 --show-output \
        --test-threads=2 || true; } >"$log" 2>&1
  else
    # The stand-in's instances do not share a GCS port: all three cases at once.
    SITL_SEED=$r cargo test -p e2e --test integration _on_the_stand_in -- --show-output \
      --test-threads=3 >"$log" 2>&1 || true
  fi
  echo "round $r/$rounds: $(grep -cE "^test .*_on_$backend \.\.\. ok" "$log") of 3 cases passed ($(($(date +%s) - start)) s)"
done

python3 - "$out" "$rounds" "$write" "$root/docs/px4.md" "$(($(date +%s) - start))" "$backend" <<'EOF'
import re
import statistics
import sys
from pathlib import Path

out, rounds, write, doc, secs, backend = Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3] == "1", Path(sys.argv[4]), sys.argv[5], sys.argv[6]
passed, values = {}, {}
for r in range(1, rounds + 1):
    text = (out / f"round-{r}.log").read_text(errors="replace")
    for case, result in re.findall(rf"^test conformance::(\w+_on_{backend}) \.\.\. (\w+)", text, re.M):
        passed.setdefault(case, [0, 0])
        passed[case][1] += 1
        passed[case][0] += result == "ok"
    for case, rest in re.findall(rf"^MEASURE (\w+_on_{backend}) (.*)$", text, re.M):
        for k, v in re.findall(r"(\w+)=(-?[0-9.]+)", rest):
            values.setdefault((case, k), []).append(float(v))
if backend == "px4":
    head = f"`scripts/px4_conformance.sh {rounds}`: {rounds} fresh PX4 v1.16 SIH starts per case, {secs} s in all."
    name = "px4_conformance"
else:
    head = (f"`scripts/px4_conformance.sh {rounds} --stand-in`: the stand-in with its PX4 SIH-like estimate, "
            f"seeds 1-{rounds}, {secs} s in all.")
    name = "standin_conformance"
lines = [head, "",
         "| case | passed |", "| --- | ---: |"]
lines += [f"| `{c}` | {p}/{n} |" for c, (p, n) in sorted(passed.items())]
lines += ["", "| case | quantity | min | median | max | runs |", "| --- | --- | ---: | ---: | ---: | ---: |"]
for (c, k), v in sorted(values.items()):
    lines.append(f"| `{c}` | {k} | {min(v):.3f} | {statistics.median(v):.3f} | {max(v):.3f} | {len(v)} |")
table = "\n".join(lines)
print(table)
if write:
    s = doc.read_text()
    a, b = f"<!-- {name}: begin -->", f"<!-- {name}: end -->"
    if a not in s or b not in s:
        sys.exit(f"no {a} ... {b} markers in {doc}")
    s = s[: s.index(a) + len(a)] + "\n" + table + "\n" + s[s.index(b):]
    doc.write_text(s)
    print(f"written to {doc}")
missing = [c for c, (p, n) in passed.items() if p < n]
if len(passed) < 3:
    sys.exit(f"only {len(passed)} cases ran: see {out}")
sys.exit(1 if missing else 0)
EOF
