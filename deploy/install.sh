#!/usr/bin/env bash
# Builds the onboard binary and installs it as a systemd service on this machine (the
# companion computer), or installs a binary built elsewhere (deploy/cross-aarch64.sh).
#
#   sudo deploy/install.sh                      build here (the onboard profile) and install
#   sudo deploy/install.sh --binary PATH        install PATH instead of building
#   sudo deploy/install.sh --prefix DIR         install under DIR (default /; for packaging)
#   sudo deploy/install.sh --relay PATH         also the bench's sensor relay (docs/hil_bench.md)
#   sudo deploy/install.sh --ros2-bridge PATH   also the ROS 2 sensor bridge (README "Real sensors")
#
# Installs /usr/local/bin/flight, /etc/systemd/system/flight.service, the README that the
# unit names (/usr/local/share/doc/flight/README.md) and, when absent,
# /etc/flight/flight.toml (from deploy/jetson.toml; an existing config is never overwritten).
# With --relay: /usr/local/bin/relay, /etc/systemd/system/relay.service and, when absent,
# /etc/flight/relay.env. With --ros2-bridge: /usr/local/bin/ros2-bridge, its unit and, when
# absent, /etc/flight/ros2_bridge.toml (from ros2_bridge/config/example.toml). Creates the
# service user `flight`. Does not start anything: run `flight doctor` first.
set -euo pipefail
cd "$(dirname "$0")/.."

prefix=""
binary=""
relay=""
bridge=""
while [ $# -gt 0 ]; do
  case "$1" in
    --binary) binary="${2:?--binary needs the path of a built flight binary}"; shift 2 ;;
    --prefix) prefix="${2:?--prefix needs a directory}"; prefix="${prefix%/}"; shift 2 ;;
    --relay) relay="${2:?--relay needs the path of a built relay binary}"; shift 2 ;;
    --ros2-bridge) bridge="${2:?--ros2-bridge needs the path of a built ros2-bridge binary}"; shift 2 ;;
    -h|--help) sed -n '2,17p' "$0"; exit 0 ;;
    *) echo "install.sh: unknown option $1" >&2; exit 1 ;;
  esac
done

if [ -z "$binary" ]; then
  cargo build --profile onboard -p flight --bin flight
  binary=target/onboard/flight
fi
# A file: `--binary flight` would name the crate directory, which `-x` lets through.
[ -f "$binary" ] && [ -x "$binary" ] || { echo "install.sh: $binary is not an executable file" >&2; exit 1; }
"$binary" --version >/dev/null 2>&1 || echo "install.sh: note: $binary does not run here (another architecture?)"

install -d "$prefix/usr/local/bin" "$prefix/etc/systemd/system" "$prefix/etc/flight" \
  "$prefix/usr/local/share/doc/flight"
install -m 0755 "$binary" "$prefix/usr/local/bin/flight"
install -m 0644 deploy/flight.service "$prefix/etc/systemd/system/flight.service"
install -m 0644 README.md "$prefix/usr/local/share/doc/flight/README.md"
if [ -n "$relay" ]; then
  [ -f "$relay" ] && [ -x "$relay" ] || { echo "install.sh: $relay is not an executable file" >&2; exit 1; }
  install -m 0755 "$relay" "$prefix/usr/local/bin/relay"
  install -m 0644 deploy/relay.service "$prefix/etc/systemd/system/relay.service"
  [ -e "$prefix/etc/flight/relay.env" ] || install -m 0644 deploy/relay.env "$prefix/etc/flight/relay.env"
  echo "installed: $prefix/usr/local/bin/relay, $prefix/etc/systemd/system/relay.service (edit $prefix/etc/flight/relay.env, add relay.key)"
fi
if [ -n "$bridge" ]; then
  [ -f "$bridge" ] && [ -x "$bridge" ] || { echo "install.sh: $bridge is not an executable file" >&2; exit 1; }
  install -m 0755 "$bridge" "$prefix/usr/local/bin/ros2-bridge"
  install -m 0644 deploy/ros2-bridge.service "$prefix/etc/systemd/system/ros2-bridge.service"
  [ -e "$prefix/etc/flight/ros2_bridge.toml" ] || install -m 0644 ros2_bridge/config/example.toml "$prefix/etc/flight/ros2_bridge.toml"
  echo "installed: $prefix/usr/local/bin/ros2-bridge, $prefix/etc/systemd/system/ros2-bridge.service (edit $prefix/etc/flight/ros2_bridge.toml)"
fi
if [ -e "$prefix/etc/flight/flight.toml" ]; then
  echo "install.sh: keeping the existing $prefix/etc/flight/flight.toml"
else
  install -m 0644 deploy/jetson.toml "$prefix/etc/flight/flight.toml"
fi

if [ -z "$prefix" ]; then
  if ! id flight >/dev/null 2>&1; then
    useradd --system --no-create-home --shell /usr/sbin/nologin --groups dialout flight
  fi
  if command -v systemctl >/dev/null 2>&1 && [ -d /run/systemd/system ]; then
    systemctl daemon-reload
  fi
fi
echo "installed: $prefix/usr/local/bin/flight, $prefix/etc/systemd/system/flight.service, $prefix/etc/flight/flight.toml"
echo "next: edit /etc/flight/flight.toml, run 'sudo -u flight flight doctor --config /etc/flight/flight.toml',"
echo "      then 'systemctl start flight' flies one mission: it arms and takes off unprompted"
echo "      (journalctl -u flight -f to watch; 'systemctl enable flight' flies one at every boot)"
