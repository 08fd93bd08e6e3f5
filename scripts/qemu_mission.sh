#!/usr/bin/env bash
# The default mission with the aarch64 onboard binary under qemu-user against the native SITL:
# what a Jetson would run, flown on this machine. Prints the flight summary and the decision
# compute time (the loop's "decision" latency line) beside a native run when --native is given.
#
#   deploy/cross-aarch64.sh && cargo build --release -p launcher
#   scripts/qemu_mission.sh [--speed X] [--native] [--instance I] [--profile onboard|release]
#
# --speed X slows the SITL (X < 1) should emulation not keep up; 1 (real time) by default.
# --native also flies the native x86-64 build (target/release/flight, built first if stale:
#   cargo build --release -p flight) for the decision compute beside it.
# --profile: which cross build (deploy/cross-aarch64.sh --profile); onboard by default.
set -euo pipefail
cd "$(dirname "$0")/.."
speed=1
native=0
instance=3
profile=onboard
while [ $# -gt 0 ]; do
  case "$1" in
    --speed) speed="${2:?--speed needs a factor}"; shift 2 ;;
    --native) native=1; shift ;;
    --instance) instance="${2:?--instance needs a number}"; shift 2 ;;
    --profile) profile="${2:?--profile needs onboard or release}"; shift 2 ;;
    -h|--help) sed -n '2,12p' "$0"; exit 0 ;;
    *) echo "qemu_mission.sh: unknown option $1" >&2; exit 1 ;;
  esac
done
ARM=target/cross/aarch64-unknown-linux-gnu/$profile/flight
SAR=target/release/sar
[ -x "$ARM" ] || { echo "build it first: deploy/cross-aarch64.sh --profile $profile" >&2; exit 1; }
[ -x "$SAR" ] || { echo "build it first: cargo build --release -p launcher" >&2; exit 1; }
OUT=$(mktemp -d)
sysid=$((instance + 1))

fly() { # $1: label, rest: the onboard command
  local label=$1; shift
  "$SAR" sitl --instance "$instance" --speed "$speed" --truth-log "$OUT/$label.truth.csv" \
    2>"$OUT/$label.sitl.err" &
  local sitl=$!
  sleep 1
  local rc=0
  "$@" run --system-id "$sysid" --log-dir "$OUT/$label" --summary-json "$OUT/$label.json" \
    >"$OUT/$label.out" 2>"$OUT/$label.err" || rc=$?
  kill -TERM "$sitl" 2>/dev/null || true
  wait "$sitl" 2>/dev/null || true
  echo "== $label (exit $rc)"
  grep -E "outcome|guidance|goals reached|collisions|flight time|min clearance|decision|stamp to" "$OUT/$label.out" || cat "$OUT/$label.err"
  grep -E "crash|stopped" "$OUT/$label.sitl.err" | tail -2 || true
  return $rc
}

status=0
# -L /: the loader and libc of the same glibc build (libc6:arm64); see deploy/cross-aarch64.sh.
fly aarch64-qemu qemu-aarch64-static -L / "$ARM" || status=$?
if [ "$native" = 1 ]; then
  echo "building the native flight binary (cargo build --release -p flight) ..."
  cargo build --release -q -p flight
  fly native target/release/flight || status=$?
fi
echo "outputs: $OUT"
exit $status
