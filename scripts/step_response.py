#!/usr/bin/env python3
"""Velocity and yaw-rate step responses of a vehicle on PX4's offboard link, by pymavlink.

Works the same against PX4 SIH and the stand-in (only MAVLink): arms, takes off to 1.5 m,
enters OFFBOARD and flies body-frame steps: forward 1 m/s for 4 s then 0 for 4 s, and a
yaw rate of 0.6 rad/s for 3 s then 0 for 3 s. Writes one CSV row per telemetry message
(t_s, phase, cmd_vx, cmd_yaw_rate, vx_fwd, yaw_rate, x, y, z, source) and prints rise time
(10-90 %), overshoot and the hold error while the command is zero. `source` is `estimate`
(LOCAL_POSITION_NED and ATTITUDE, what the autopilot believes) or `truth` (HIL_STATE_QUATERNION
from the display link, 19410 + I, which PX4 SIH and the stand-in both send); the figures are
computed from the truth when it is there.

    scripts/step_response.py [--instance I] [--out steps.csv]
"""

import argparse
import csv
import math
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
# --help before the imports a fresh machine may not have yet: the header reads without them.
if sys.argv[1:2] in (["-h"], ["--help"]):
    print(__doc__)
    sys.exit(0)

from pymavlink import mavutil  # noqa: E402

MAV = mavutil.mavlink
BODY_NED = 8
VEL_YAWRATE = 0x05C7


def main():
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--instance", type=int, default=0)
    ap.add_argument("--out", default="steps.csv")
    args = ap.parse_args()
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{14540 + args.instance}",
                                   source_system=255, source_component=191)
    truth = mavutil.mavlink_connection(f"udpin:127.0.0.1:{19410 + args.instance}",
                                       source_system=255, source_component=200)
    if m.wait_heartbeat(timeout=10) is None:
        sys.exit("no HEARTBEAT")
    st = {"pos": None, "vel": None, "yaw": 0.0, "yawspeed": 0.0, "mode": None, "armed": False,
          "landed": None, "health": 0}
    rows = []
    t0 = time.time()
    phase = ["idle"]
    cmd = [0.0, 0.0]

    def pump(timeout=0.01):
        end = time.time() + timeout
        while True:
            tm = truth.recv_match(type="HIL_STATE_QUATERNION", blocking=False)
            while tm is not None:
                if phase[0] != "idle":
                    w, x, y, z = tm.attitude_quaternion
                    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
                    c, s = math.cos(yaw), math.sin(yaw)
                    # Position relative to the first fix, metres (equirectangular).
                    if "geo0" not in st:
                        st["geo0"] = (tm.lat, tm.lon, tm.alt)
                    la0, lo0, al0 = st["geo0"]
                    n = (tm.lat - la0) * 1e-7 * math.pi / 180 * 6371000
                    e = (tm.lon - lo0) * 1e-7 * math.pi / 180 * 6371000 * math.cos(la0 * 1e-7 * math.pi / 180)
                    d = -(tm.alt - al0) * 1e-3
                    rows.append([time.time() - t0, phase[0], cmd[0], cmd[1],
                                 (c * tm.vx + s * tm.vy) * 0.01, tm.yawspeed, n, e, d, "truth"])
                tm = truth.recv_match(type="HIL_STATE_QUATERNION", blocking=False)
            msg = m.recv_match(blocking=True, timeout=max(0.0, end - time.time()))
            if msg is None:
                return
            t = msg.get_type()
            if t == "LOCAL_POSITION_NED":
                st["pos"] = (msg.x, msg.y, msg.z)
                st["vel"] = (msg.vx, msg.vy, msg.vz)
                if phase[0] != "idle":
                    c, s = math.cos(st["yaw"]), math.sin(st["yaw"])
                    rows.append([time.time() - t0, phase[0], cmd[0], cmd[1],
                                 c * msg.vx + s * msg.vy, st["yawspeed"], msg.x, msg.y, msg.z,
                                 "estimate"])
            elif t == "ATTITUDE":
                st["yaw"], st["yawspeed"] = msg.yaw, msg.yawspeed
            elif t == "HEARTBEAT" and msg.get_srcComponent() == 1:
                st["mode"], st["armed"] = msg.custom_mode, bool(msg.base_mode & 128)
            elif t == "EXTENDED_SYS_STATE":
                st["landed"] = msg.landed_state
            elif t == "SYS_STATUS":
                st["health"] = msg.onboard_control_sensors_health

    def wait(what, pred, timeout):
        end = time.time() + timeout
        while time.time() < end:
            pump(0.02)
            if pred():
                return
        sys.exit(f"timed out: {what}; state {st}")

    def command(c, p):
        """Sends a command; returns every result answered within 0.3 s of the first."""
        for _ in range(3):
            m.mav.command_long_send(m.target_system, 1, c, 0, *p)
            end = time.time() + 1
            results = []
            while time.time() < end:
                msg = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.05)
                if msg and msg.command == c:
                    results.append(msg.result)
                    end = min(end, time.time() + 0.3)
            if results:
                return results
        return None

    def send(vx, yr):
        m.mav.set_position_target_local_ned_send(0, m.target_system, 1, BODY_NED, VEL_YAWRATE,
                                                 0, 0, 0, vx, 0, 0, 0, 0, 0, 0, yr)

    wait("healthy", lambda: st["health"] & 0x10000000 and st["pos"] is not None, 30)
    m.mav.param_set_send(m.target_system, 1, b"MIS_TAKEOFF_ALT", 1.5, MAV.MAV_PARAM_TYPE_REAL32)
    r = command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, [1, 0, 0, 0, 0, 0, 0])
    if r != [0]:
        sys.exit(f"arming refused: {r}")
    command(MAV.MAV_CMD_NAV_TAKEOFF, [math.nan, 0, 0, math.nan, math.nan, math.nan, math.nan])
    wait("take-off done", lambda: st["mode"] == (4 << 16 | 3 << 24) and st["landed"] == 2
         and st["pos"][2] < -1.0, 20)
    pump(2.0)
    for _ in range(10):
        send(0, 0)
        pump(0.02)
    print(f"DO_SET_MODE OFFBOARD answered {command(MAV.MAV_CMD_DO_SET_MODE, [129, 6, 0, 0, 0, 0, 0])}")
    wait("OFFBOARD", lambda: (send(0, 0) or True) and st["mode"] == 6 << 16, 3)
    for name, vx, yr, dur in [("settle", 0, 0, 2), ("vx_step", 1.0, 0, 4), ("vx_stop", 0, 0, 4),
                              ("yaw_step", 0, 0.6, 3), ("yaw_stop", 0, 0, 3)]:
        phase[0], cmd[0], cmd[1] = name, vx, yr
        end = time.time() + dur
        while time.time() < end:
            send(vx, yr)
            pump(0.02)
    phase[0] = "idle"
    command(MAV.MAV_CMD_NAV_LAND, [0, 0, 0, math.nan, math.nan, math.nan, math.nan])
    wait("landed", lambda: st["landed"] == 1, 20)
    with open(args.out, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "phase", "cmd_vx", "cmd_yaw_rate", "vx_fwd", "yaw_rate", "x", "y", "z",
                    "source"])
        w.writerows(rows)
    report(rows)


def step_figures(rows, phase, col, target):
    pts = [(r[0], r[col]) for r in rows if r[1] == phase]
    if not pts:
        return None
    t0 = pts[0][0]
    r10 = next((t for t, v in pts if v >= 0.1 * target), None)
    r90 = next((t for t, v in pts if v >= 0.9 * target), None)
    peak = max(v for _, v in pts)
    return {"rise_s": (r90 - r10) if r10 is not None and r90 is not None else None,
            "t90_s": (r90 - t0) if r90 is not None else None,
            "overshoot_pct": 100.0 * max(0.0, peak - target) / target}


def report(rows):
    truth = [r for r in rows if r[9] == "truth"]
    print(f"figures from the {'truth' if truth else 'estimate'}")
    rows = truth or rows
    vx = step_figures(rows, "vx_step", 4, 1.0)
    yr = step_figures(rows, "yaw_step", 5, 0.6)
    stop = [r for r in rows if r[1] == "vx_stop"]
    settle = [r for r in rows if r[1] == "settle"]
    hold = max((math.hypot(r[6] - settle[0][6], r[7] - settle[0][7]) for r in settle), default=0)
    print(f"vx step 1 m/s: {vx}")
    print(f"yaw-rate step 0.6 rad/s: {yr}")
    if stop:
        print(f"stop: travelled {math.hypot(stop[-1][6] - stop[0][6], stop[-1][7] - stop[0][7]):.2f} m after the zero command")
    print(f"hold: wandered {hold:.3f} m in 2 s of zero command")


if __name__ == "__main__":
    main()
