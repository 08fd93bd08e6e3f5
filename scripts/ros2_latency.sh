#!/usr/bin/env bash
# What ROS 2 costs the flight process (issue 28): the default mission flown twice in one run,
# release build, the SITL and `flight run` as two processes both times: once straight over
# iceoryx2, once with every sensor stream through ROS 2 (the SITL's sensors on another
# vehicle's services, `ros2-bridge` with [sensors_out], a Cyclone DDS node republishing under
# the drivers' names, `ros2-bridge` into the vehicle's services), as
# launcher/tests/integration/ros2.rs flies it. Prints each flight's summary line for "sample
# stamp to setpoint" and the vehicle bridge's per-stream figures (arrival to publish, stamp to
# publish), and each bridge's CPU. Needs the `cyclonedds` Python package.
#
#   scripts/ros2_latency.sh [--out DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
out=""
while [ $# -gt 0 ]; do
  case "$1" in
    --out) out="${2:?--out needs a directory}"; shift 2 ;;
    -h|--help) sed -n '2,11p' "$0"; exit 0 ;;
    *) echo "ros2_latency.sh: unknown option $1" >&2; exit 1 ;;
  esac
done
out=${out:-$(mktemp -d)}
mkdir -p "$out"
cargo build --release -q -p launcher -p flight -p ros2_bridge
bin=target/release
domain=44
fly() { # name, extra sitl args...
  local name=$1; shift
  "$bin/sar" sitl --instance 78 "$@" >/dev/null 2>"$out/$name.sitl.err" &
  local sitl=$!
  sleep 2
  "$bin/flight" run --system-id 79 --log-dir "$out/$name" --summary-json "$out/$name.json" \
    >"$out/$name.txt" 2>"$out/$name.err" || true
  kill -TERM "$sitl" 2>/dev/null || true
  wait "$sitl" 2>/dev/null || true
  echo "$name: $(grep -E 'outcome|sample stamp to setpoint' "$out/$name.txt" | tr -s ' ' | paste -sd ';')"
}
fly direct
cat >"$out/sim.toml" <<EOF
domain_id = $domain
system_id = 79
interfaces = ["127.0.0.1"]
[sensors_out]
system_id = 179
map_frame = "nwu"
EOF
{
  printf 'domain_id = %s\nsystem_id = 79\ninterfaces = ["127.0.0.1"]\n' "$domain"
  cat tests/py/ros2_peer_topics.toml
  printf '[pose]\ntopic = "/pose"\ntype = "PoseStamped"\nmap_frame = "nwu"\n'
} >"$out/vehicle.toml"
"$bin/ros2-bridge" --config "$out/sim.toml" >"$out/bridge_sim.txt" 2>&1 &
b1=$!
"$bin/ros2-bridge" --config "$out/vehicle.toml" --stats-json "$out/bridge_vehicle.json" >"$out/bridge_vehicle.txt" 2>&1 &
b2=$!
python3 tests/py/ros2_peer.py --domain "$domain" --relay /sim --seconds 600 >"$out/relay.txt" 2>&1 &
relay=$!
fly ros2 --sensor-id 179
# The bridges' CPU over their lifetime (seconds of CPU, seconds of wall).
cpu_in=$(ps -o times= -p "$b2" | tr -d ' '); wall_in=$(ps -o etimes= -p "$b2" | tr -d ' ')
cpu_out=$(ps -o times= -p "$b1" | tr -d ' '); wall_out=$(ps -o etimes= -p "$b1" | tr -d ' ')
kill -TERM "$relay" "$b2" "$b1" 2>/dev/null || true
wait "$relay" "$b2" "$b1" 2>/dev/null || true
echo "vehicle bridge (arrival to publish; stamp to publish):"
grep -E '^(imu|scan|depth|slam)' "$out/bridge_vehicle.txt"
echo "relay: $(cat "$out/relay.txt")"
echo "CPU: vehicle bridge ${cpu_in} s over ${wall_in} s, sim bridge ${cpu_out} s over ${wall_out} s"
echo "files: $out"
