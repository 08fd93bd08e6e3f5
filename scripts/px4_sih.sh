#!/usr/bin/env bash
# Starts (or stops) the PX4 v1.16 SITL build that PX4_SIH names, flying its SIH quadrotor
# (airframe 10040, sihsim_quadx), headless, MAVLink on loopback only. PX4 is never part of
# this project: build it outside the checkout (../shared/px4/README.md) and point PX4_SIH at
# its build directory (.../PX4-Autopilot/build/px4_sitl_default).
#
#   scripts/px4_sih.sh start [-i N] [--fresh] [--vision] [--truth-hz HZ]
#   scripts/px4_sih.sh stop  [-i N]
#
# Instance N (default 0) binds 14580+N (offboard link, sends to 14540+N), 18570+N (GCS, sends
# to 14550 whatever N: PX4 gives that link no remote port) and 19450+N (SIH display:
# HIL_STATE_QUATERNION to 19410+N); system id N+1.
#   --fresh       wipe parameters and dataman first, so every start is the same
#   --vision      EKF2 on external vision (the flight process's ODOMETRY) instead of GPS
#   --truth-hz    rate of the ground truth on the display link (default 100; PX4's own: 25)
# PX4_EV_CTRL overrides EKF2_EV_CTRL under --vision (default 15; 11 leaves velocity out).
# `start` returns once PX4 is ready for a client (its startup script finished and the
# display link streams). Run dir: $PX4_RUN_DIR (default ./px4-run), pid and console log there.
set -euo pipefail

die() { echo "px4_sih.sh: $*" >&2; exit 1; }
cmd=${1:-}; shift || true
case "$cmd" in -h|--help) sed -n '2,18p' "$0"; exit 0 ;; esac
inst=0 fresh=0 vision=0 truth_hz=100
while [ $# -gt 0 ]; do
  case "$1" in
    -i) inst=${2:?-i needs a number}; shift ;;
    --fresh) fresh=1 ;;
    --vision) vision=1 ;;
    --truth-hz) truth_hz=${2:?--truth-hz needs a rate}; shift ;;
    *) die "unknown argument $1" ;;
  esac
  shift
done
[[ "$inst" =~ ^[0-9]$ ]] || die "-i takes 0..9"

run_dir=${PX4_RUN_DIR:-$PWD/px4-run}/$inst
pidfile=$run_dir/px4.pid
log=$run_dir/px4.log

stop() {
  if [ -f "$pidfile" ] && kill -0 "$(cat "$pidfile")" 2>/dev/null; then
    local pid; pid=$(cat "$pidfile")
    kill -TERM -- "-$pid" 2>/dev/null || kill -TERM "$pid" 2>/dev/null || true
    for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
    kill -KILL -- "-$pid" 2>/dev/null || true
    echo "px4_sih.sh: instance $inst stopped"
  fi
  rm -f "$pidfile"
}

case "$cmd" in
  stop) stop; exit 0 ;;
  start) ;;
  *) sed -n '2,17p' "$0"; exit 2 ;;
esac

build=${PX4_SIH:?set PX4_SIH to a PX4 v1.16 build directory (build/px4_sitl_default)}
[ -x "$build/bin/px4" ] || die "no PX4 binary at $build/bin/px4"
[ -d "$build/etc" ] || die "no $build/etc (ROMFS) beside the binary"
stop
mkdir -p "$run_dir"
if [ "$fresh" = 1 ]; then
  rm -rf "$run_dir"/parameters*.bson "$run_dir/dataman" "$run_dir/eeprom" "$run_dir/log"
fi

# Parameters PX4's startup script applies (PX4_PARAM_<name>):
#   COM_RC_IN_MODE 4    no RC expected: no RC-loss failsafe, arming without RC
#   NAV_DLL_ACT 0       no action on GCS link loss (the flight process is not a GCS)
#   COM_RCL_EXCEPT 4    RC loss ignored in OFFBOARD
params=(PX4_PARAM_COM_RC_IN_MODE=4 PX4_PARAM_NAV_DLL_ACT=0 PX4_PARAM_COM_RCL_EXCEPT=4)
if [ "$vision" = 1 ]; then
  # EKF2 on external vision: position, velocity and yaw from ODOMETRY (EKF2_EV_CTRL bits
  # 0 horizontal, 1 vertical, 2 velocity, 3 yaw = 15); GPS off; height from vision
  # (EKF2_HGT_REF 3); EV delay 10 ms. The flight process must send the pose in LOCAL_NED
  # and set an origin (docs/px4.md).
  params+=(PX4_PARAM_EKF2_EV_CTRL=${PX4_EV_CTRL:-15} PX4_PARAM_EKF2_GPS_CTRL=0 PX4_PARAM_EKF2_HGT_REF=3
           PX4_PARAM_EKF2_EV_DELAY=10)
fi

cd "$run_dir"
# setsid: PX4 and its shell helpers form one process group that `stop` ends together.
setsid env PX4_SYS_AUTOSTART=10040 PX4_SIMULATOR=sihsim PX4_SIM_MODEL=sihsim_quadx "${params[@]}" \
  bash -c 'echo $$ > px4.pid; exec "$0" -d -i "$1" -w "$2" "$3"' \
  "$build/bin/px4" "$inst" "$run_dir" "$build/etc" </dev/null >"$log" 2>&1 &

for _ in $(seq 600); do
  grep -q "Startup script returned successfully" "$log" 2>/dev/null && break
  [ -f "$pidfile" ] && ! kill -0 "$(cat "$pidfile")" 2>/dev/null && die "PX4 exited; see $log"
  sleep 0.1
done
grep -q "Startup script returned successfully" "$log" || die "PX4 did not finish its startup script in 60 s; see $log"
# Raise the ground truth rate on the display link (PX4 sends 25 Hz by default).
"$build/bin/px4-mavlink" --instance "$inst" stream -u $((19450 + inst)) -s HIL_STATE_QUATERNION -r "$truth_hz" >/dev/null 2>&1 \
  || echo "px4_sih.sh: could not raise HIL_STATE_QUATERNION to $truth_hz Hz (PX4's 25 Hz stays)" >&2
echo "px4_sih.sh: PX4 SIH instance $inst up (pid $(cat "$pidfile")), system $((inst + 1)), log $log"
