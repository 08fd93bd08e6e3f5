#!/usr/bin/env bash
# Re-measures the headline figures that the README and docs/ quote, and writes them as one
# dated table (docs/figures/DATE.md unless --out names another file), with the command, the
# machine and the date of each, so the docs can point at a run instead of copying numbers.
#
#   scripts/figures.sh [--slow] [--out FILE] [--runs N]
#
# Always: the default mission's summary (`cargo run --release`, N runs, default 1), the
# onboard process's CPU and memory on it (`/usr/bin/time -v`, beside `sar sitl`), the
# benches (flight: safety_filter, control_latency; perception: wake; policy: inference;
# train: train_env, td3_update) and the binary sizes (release `sar` and `flight`, the
# `onboard` `flight`). --slow also: the aarch64 cross build (deploy/cross-aarch64.sh, about
# 11 minutes cold) and the qemu mission (scripts/qemu_mission.sh --native); they need
# Debian's cross toolchain and qemu-user (deploy/cross-aarch64.sh's header).
# Release builds first (minutes on two cores); nothing else should run meanwhile: every
# figure here is a timing on a noisy machine.
set -euo pipefail
cd "$(dirname "$0")/.."
slow=0
runs=1
out=""
while [ $# -gt 0 ]; do
  case "$1" in
    --slow) slow=1; shift ;;
    --out) out="${2:?--out needs a file}"; shift 2 ;;
    --runs) runs="${2:?--runs needs a number}"; shift 2 ;;
    -h|--help) sed -n '2,15p' "$0"; exit 0 ;;
    *) echo "figures.sh: unknown option $1" >&2; exit 1 ;;
  esac
done
[[ "$runs" =~ ^[1-9][0-9]*$ ]] || { echo "figures.sh: --runs takes a positive number" >&2; exit 1; }
day=$(date -u +%Y-%m-%d)
out=${out:-docs/figures/$day.md}
mkdir -p "$(dirname "$out")"
work=$(mktemp -d)
machine="$(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ *//')"
commit=$(git rev-parse --short HEAD 2>/dev/null || echo unknown)

row() { # figure, value, command
  printf '| %s | %s | `%s` |\n' "$1" "$2" "$3" >>"$work/rows.md"
}

# A bench's printed lines, as one table cell.
bench() { # crate, bench, grep pattern
  local log="$work/bench_$2.txt"
  cargo bench -q -p "$1" --bench "$2" >"$log" 2>&1 || { row "$2" "FAILED (see $log)" "cargo bench -p $1 --bench $2"; return; }
  row "$2" "$(grep -E "$3" "$log" | sed 's/^ *//; s/|/\//g' | paste -sd ';' | sed 's/;/; /g')" \
    "cargo bench -p $1 --bench $2"
}

size() { # label, file
  if [ -f "$2" ]; then
    row "size: $1" "$(stat -c %s "$2") bytes" "$3"
  else
    row "size: $1" "not built" "$3"
  fi
}

echo "figures.sh: release builds ..." >&2
cargo build --release -q -p launcher -p flight
cargo build --profile onboard -q -p flight

for i in $(seq 1 "$runs"); do
  echo "figures.sh: default mission, run $i of $runs ..." >&2
  cargo run --release -q -- mission --log-dir "$work/logs" --summary-json "$work/mission_$i.json" \
    >"$work/mission_$i.txt" 2>&1 || true
  row "default mission, run $i" \
    "$(grep -E '^(outcome|goals reached|flight time|min clearance|decision compute|sample stamp)' "$work/mission_$i.txt" \
       | sed 's/  */ /g; s/ (with the SITL.*)//' | paste -sd ';' | sed 's/;/; /g')" \
    "cargo run --release"
done

echo "figures.sh: the onboard process's CPU and memory ..." >&2
cpu_cmd="/usr/bin/time -v target/release/flight run --system-id 3 (beside target/release/sar sitl --instance 2)"
if [ -x /usr/bin/time ]; then
  target/release/sar sitl --instance 2 >"$work/cpu_sitl.txt" 2>&1 &
  sitl_pid=$!
  sleep 2
  /usr/bin/time -v target/release/flight run --system-id 3 --log-dir "$work/cpu_logs" \
    >"$work/cpu.txt" 2>&1 || true
  kill -INT "$sitl_pid" 2>/dev/null || true
  wait "$sitl_pid" 2>/dev/null || true
  # Wall clock as h:mm:ss or m:ss.ss; user and system in seconds; RSS in kB.
  row "flight process, default mission" "$(awk -F': ' '
      /User time/ {u = $2} /System time/ {s = $2} /Maximum resident/ {r = $2}
      /Elapsed \(wall clock\)/ {n = split($2, p, ":"); w = 0; for (i = 1; i <= n; i++) w = w * 60 + p[i]}
      /^outcome/ {o = $0; gsub(/  +/, " ", o)}
      END {if (w > 0) printf "%s; user %.2f s + system %.2f s over %.1f s: %.1f %% of one core; max RSS %.1f MB",
             o, u, s, w, 100 * (u + s) / w, r / 1000; else print "FAILED (no timing)"}' "$work/cpu.txt")" \
    "$cpu_cmd"
else
  row "flight process, default mission" "not run: no /usr/bin/time (Debian: apt-get install time)" "$cpu_cmd"
fi

echo "figures.sh: benches ..." >&2
bench flight safety_filter "per decision|map update|apply"
bench flight control_latency "ratio|bare|normal|SCHED"
bench perception wake "median"
bench policy inference "median|us"
bench train train_env "decisions/s|per decision"
bench train td3_update "median|updates/s"

size "flight, x86-64, release" target/release/flight "cargo build --release -p flight"
size "flight, x86-64, onboard" target/onboard/flight "cargo build --profile onboard -p flight"
size "sar, x86-64, release" target/release/sar "cargo build --release -p launcher"

# The cross tools first: a machine without them keeps its target/cross.
missing=""
if [ "$slow" = 1 ]; then
  for t in "${RUSTC_CROSS:-/usr/bin/rustc}" "${CARGO_CROSS:-/usr/bin/cargo}" aarch64-linux-gnu-gcc \
    qemu-aarch64-static; do
    command -v "$t" >/dev/null || missing="$missing $t"
  done
  [ -z "$missing" ] || row "cross build" "not run: missing$missing (deploy/cross-aarch64.sh's header)" \
    "deploy/cross-aarch64.sh"
fi
if [ "$slow" = 1 ] && [ -z "$missing" ]; then
  echo "figures.sh: cross build (cold target/cross) ..." >&2
  rm -rf target/cross
  start=$(date +%s)
  if deploy/cross-aarch64.sh >"$work/cross.txt" 2>&1; then
    row "cross build, cold" "$(( $(date +%s) - start )) s" "deploy/cross-aarch64.sh"
    size "flight, aarch64, onboard" target/cross/aarch64-unknown-linux-gnu/onboard/flight "deploy/cross-aarch64.sh"
    scripts/qemu_mission.sh --native >"$work/qemu.txt" 2>&1 || true
    row "qemu mission" "$(grep -E '^==|outcome|goals reached|decision compute' "$work/qemu.txt" \
       | sed 's/  */ /g' | paste -sd ';' | sed 's/;/; /g')" "scripts/qemu_mission.sh --native"
  else
    row "cross build" "FAILED ($(tail -1 "$work/cross.txt"))" "deploy/cross-aarch64.sh"
  fi
fi

{
  echo "# Figures of $day"
  echo
  echo "Written by \`scripts/figures.sh\` at commit $commit on this machine: $machine."
  echo "One run of each unless the row says otherwise; timings on a shared VM vary by tens of"
  echo "percent between runs (docs/benchmarks.md)."
  echo
  echo "| figure | value | command |"
  echo "| --- | --- | --- |"
  cat "$work/rows.md"
} >"$out"
echo "figures.sh: wrote $out (raw outputs in $work)" >&2
