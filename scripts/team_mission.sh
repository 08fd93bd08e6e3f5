#!/usr/bin/env bash
# A team mission on the bundled team arena (or MAP): N vehicles (1 or 2 on the team arena;
# as many as MAP has start poses) in one SITL world, the allocation server, one flight process
# per vehicle. Prints the server's timed events.
# Usage: scripts/team_mission.sh N [team server options, e.g. --allocator matching]
# Environment: PROFILE=release builds and runs the release binaries; FLIGHT_ARGS are passed
# to every flight process (e.g. FLIGHT_ARGS="--policy runs/c1/best/manifest.json"); MAP
# another map (e.g. a layout from `sar team-copy --save-layouts DIR`); KILL_AFTER_S kills the
# last vehicle's flight process that many seconds in (a vehicle failing mid-mission).
set -euo pipefail
cd "$(dirname "$0")/.."
case "${1:-}" in -h|--help) sed -n '2,9p' "$0"; exit 0 ;; esac
N=${1:-2}; shift || true
PROFILE=${PROFILE:-debug}
if [ "$PROFILE" = release ]; then
  cargo build -q --release -p launcher -p flight -p team
else
  cargo build -q -p launcher -p flight -p team
fi
B=target/$PROFILE
M=${MAP:-world/maps/team_arena.toml}
OUT=$(mktemp -d)
ids=$(seq -s, 51 $((50 + N)))
$B/sar sitl --instance 50 --vehicles "$N" --map $M 2>"$OUT/sitl.err" &
sitl=$!
$B/team server --map $M --listen 127.0.0.1:14750 --vehicles "$ids" "$@" 2>"$OUT/server.err" &
server=$!
sleep 1
flights=()
for k in $(seq 1 "$N"); do
  id=$((50 + k))
  $B/flight run --system-id $id --map $M --team-server 127.0.0.1:14750 \
    --log-dir "$OUT/v$id" --summary-json "$OUT/v$id.json" ${FLIGHT_ARGS:-} \
    >"$OUT/v$id.out" 2>"$OUT/v$id.err" &
  flights+=($!)
done
if [ -n "${KILL_AFTER_S:-}" ]; then
  (sleep "$KILL_AFTER_S"; kill -KILL "${flights[-1]}" 2>/dev/null && echo "killed vehicle $((50 + N))'s flight process at ${KILL_AFTER_S} s") &
fi
for p in "${flights[@]}"; do wait "$p" || echo "a flight process ended with an error or was killed (see $OUT)"; done
wait $server || true
kill -TERM $sitl; wait $sitl || true
grep "t=" "$OUT/server.err"
grep stopped "$OUT/sitl.err"
for k in $(seq 1 "$N"); do grep -E "outcome|goals reached" "$OUT/v$((50 + k)).out"; done
echo "logs and summaries: $OUT"
