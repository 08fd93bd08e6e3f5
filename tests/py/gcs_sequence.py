#!/usr/bin/env python3
"""An independent MAVLink peer: drives the stand-in vehicle with pymavlink only.

Behaves as a ground-control program would on PX4's GCS link: listens where the vehicle sends
(udpin 14550+i), waits for HEARTBEAT, checks health and position, arms, takes off, flies an
offboard velocity square of 2 m legs, lands and waits for the disarm. Exits 0 on success and
prints one line per step; any failure exits 1 with the reason.

The ground truth comes from the display link (udpin 19410+i: HIL_STATE_QUATERNION, which PX4
SIH and the stand-in both send): the take-off height is checked on it, since PX4 SIH's EKF2
drifts about 1.5 m during the climb (../shared/px4/README.md) and an estimate short of 1 m for
5 s after a good take-off failed this check on PX4 half the time. One `MEASURE` line at the end
carries every measured quantity for `scripts/px4_conformance.sh`.
"""

import argparse
import math
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from display_truth import Truth  # noqa: E402

MAV = mavutil.mavlink
PX4_OFFBOARD = 6
PX4_AUTO = 4
PX4_SUB_LOITER = 3
VEL_YAWRATE_MASK = 0x05C7
TAKEOFF_M = 2.5


def fail(msg):
    print(f"FAIL: {msg}", flush=True)
    sys.exit(1)


class Gcs:
    def __init__(self, url):
        self.m = mavutil.mavlink_connection(url, source_system=255, source_component=190)
        self.pos = None
        self.vel = None
        self.landed = None
        self.armed = False
        self.custom_mode = None
        self.sys_status = None
        self.home = None
        self.texts = []
        self.params = {}
        self.truth = None

    def pump(self, timeout=0.05):
        """Reads every message available within `timeout`, updating the state."""
        if self.truth is not None:
            self.truth.pump()
        end = time.time() + timeout
        got = []
        while True:
            msg = self.m.recv_match(blocking=True, timeout=max(0.0, end - time.time()))
            if msg is None:
                return got
            if msg.get_srcSystem() != self.m.target_system:
                continue
            got.append(msg)
            t = msg.get_type()
            if t == "HEARTBEAT" and msg.get_srcComponent() == 1:
                self.armed = bool(msg.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED)
                self.custom_mode = msg.custom_mode
            elif t == "LOCAL_POSITION_NED":
                self.pos = (msg.x, msg.y, msg.z)
                self.vel = (msg.vx, msg.vy, msg.vz)
            elif t == "EXTENDED_SYS_STATE":
                self.landed = msg.landed_state
            elif t == "SYS_STATUS":
                self.sys_status = msg
            elif t == "HOME_POSITION":
                self.home = (msg.x, msg.y, msg.z)
            elif t == "PARAM_VALUE":
                self.params[msg.param_id] = msg.param_value
            elif t == "STATUSTEXT":
                self.texts.append(msg.text)

    def wait(self, what, pred, timeout):
        end = time.time() + timeout
        while time.time() < end:
            self.pump()
            if pred():
                return
        fail(f"timed out waiting for {what}")

    def command(self, cmd, params, expect=MAV.MAV_RESULT_ACCEPTED):
        for attempt in range(3):
            self.m.mav.command_long_send(
                self.m.target_system, self.m.target_component, cmd, attempt, *params
            )
            end = time.time() + 1.0
            while time.time() < end:
                for msg in self.pump(0.05):
                    if msg.get_type() == "COMMAND_ACK" and msg.command == cmd:
                        if msg.result != expect:
                            fail(f"command {cmd}: result {msg.result}, expected {expect}")
                        return
        fail(f"command {cmd}: no COMMAND_ACK")

    def send_velocity(self, vx, vy, vz):
        self.m.mav.set_position_target_local_ned_send(
            0, self.m.target_system, self.m.target_component, MAV.MAV_FRAME_LOCAL_NED,
            VEL_YAWRATE_MASK, 0, 0, 0, vx, vy, vz, 0, 0, 0, 0, 0,
        )


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--instance", type=int, default=0)
    args = ap.parse_args()
    gcs = Gcs(f"udpin:127.0.0.1:{14550 + args.instance}")
    gcs.truth = Truth(args.instance)
    # PX4 sends every instance's GCS link to 14550: listen for the expected system only, as
    # a ground station with several vehicles does.
    want = args.instance + 1
    end = time.time() + 10
    hb = None
    while hb is None and time.time() < end:
        msg = gcs.m.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
        if msg is not None and msg.get_srcSystem() == want and msg.get_srcComponent() == 1:
            hb = msg
    if hb is None:
        fail(f"no HEARTBEAT from system {want}")
    gcs.m.target_system, gcs.m.target_component = want, 1
    if hb.autopilot != MAV.MAV_AUTOPILOT_PX4 or hb.type != MAV.MAV_TYPE_QUADROTOR:
        fail(f"not a PX4 quadrotor: autopilot {hb.autopilot} type {hb.type}")
    print(f"heartbeat from system {gcs.m.target_system}", flush=True)

    # What MAVSDK and QGC ask for at connect.
    gcs.command(MAV.MAV_CMD_REQUEST_MESSAGE, [MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0])
    gcs.command(MAV.MAV_CMD_REQUEST_MESSAGE, [MAV.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0])
    gcs.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, [MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20000, 0, 0, 0, 0, 0])
    gcs.wait("SYS_STATUS, position, landed state and home",
             lambda: gcs.sys_status and gcs.pos and gcs.landed is not None and gcs.home, 5)
    # Health is not instant after boot (PX4 SIH needs its estimator to settle): wait for it.
    checks = [(1, "gyro"), (2, "accel"), (4, "mag"), (0x20, "gps/local position"),
              (0x10000000, "pre-arm")]
    t_health = time.time()
    end = t_health + 30
    while True:
        gcs.pump()
        health = gcs.sys_status.onboard_control_sensors_health
        bad = [name for bit, name in checks if not health & bit]
        if not bad:
            break
        if time.time() > end:
            fail(f"not healthy in SYS_STATUS after 30 s: {', '.join(bad)}")
    if gcs.landed != MAV.MAV_LANDED_STATE_ON_GROUND:
        fail(f"landed state {gcs.landed} before take-off")
    print("health ok, on ground", flush=True)

    # Parameters: read one, write one, as PX4 clients do.
    # 2.5 m up: PX4 SIH's EKF2 ends a 1.5 m take-off 0.6-0.8 m up in truth, and its drift
    # during the square then set one vehicle down on the ground, where it stayed for a leg
    # (`scripts/px4_conformance.sh`, docs/px4.md).
    gcs.m.mav.param_set_send(gcs.m.target_system, 1, b"MIS_TAKEOFF_ALT", TAKEOFF_M, MAV.MAV_PARAM_TYPE_REAL32)
    gcs.wait("PARAM_VALUE echo", lambda: abs(gcs.params.get("MIS_TAKEOFF_ALT", 0.0) - TAKEOFF_M) < 1e-4, 3)

    gcs.wait("ground truth on the display link", lambda: gcs.truth.last is not None, 5)
    truth0 = gcs.truth.ned()
    measure = {}
    gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, [1, 0, 0, 0, 0, 0, 0])
    gcs.wait("armed", lambda: gcs.armed, 3)
    t_cmd = time.time()
    gcs.command(MAV.MAV_CMD_NAV_TAKEOFF, [math.nan, 0, 0, math.nan, math.nan, math.nan, math.nan])
    # PX4 ends the take-off by switching to HOLD in the air.
    gcs.wait("in air", lambda: gcs.landed == MAV.MAV_LANDED_STATE_IN_AIR
             and gcs.custom_mode == (PX4_AUTO << 16 | PX4_SUB_LOITER << 24), 15)
    measure["takeoff_to_hold_s"] = time.time() - t_cmd
    # The height by the ground truth, within 1.2 m of the height asked for, within 5 s of
    # HOLD: over fifteen fresh starts PX4 SIH stopped 0.59-1.30 m up in truth from 1.5 m asked
    # for, while its estimate read 0.77-1.64 m (EKF2 drifts in the climb;
    # `scripts/px4_conformance.sh`, docs/px4.md), so the estimate is measured, not checked, and
    # the bound catches a take-off that did not happen or ran away.
    up = lambda: -(gcs.truth.ned()[2] - truth0[2])  # noqa: E731
    gcs.wait("take-off height by the ground truth",
             lambda: TAKEOFF_M - 1.2 < up() < TAKEOFF_M + 1.2, 5)
    gcs.pump(1.0)
    start = gcs.pos
    start_truth = gcs.truth.ned()
    measure["takeoff_truth_m"] = up()
    measure["takeoff_est_m"] = -(start[2] - gcs.home[2]) if gcs.home else -start[2]
    print(f"took off to {start[2]:.2f} by the estimate, {up():.2f} m up by the ground truth",
          flush=True)

    # PX4 wants a setpoint within COM_OF_LOSS_T before the switch to OFFBOARD.
    t0 = time.time()
    while time.time() - t0 < 0.3:
        gcs.send_velocity(0, 0, 0)
        gcs.pump(0.02)
    t_cmd = time.time()
    gcs.command(MAV.MAV_CMD_DO_SET_MODE, [MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV.MAV_MODE_FLAG_SAFETY_ARMED,
                                          PX4_OFFBOARD, 0, 0, 0, 0, 0])
    gcs.wait("OFFBOARD in HEARTBEAT", lambda: (gcs.send_velocity(0, 0, 0) or True)
             and gcs.custom_mode == PX4_OFFBOARD << 16, 3)
    measure["offboard_in_heartbeat_s"] = time.time() - t_cmd
    print("offboard", flush=True)

    # Each leg: closed-loop velocity (P gain 1/s, 1 m/s cap) towards the corner for 6 s, then
    # the corner error is the distance left, by the vehicle's own estimate. The same script and
    # bound on every backend: PX4 SIH leaves 0.10-0.88 m (its velocity estimate is off by
    # 0.2-0.4 m/s; `scripts/px4_conformance.sh`, docs/px4.md), so 1.2 m, more than half a
    # 2 m leg, catches a leg that went wrong, not PX4's wander.
    corners = [(2, 0), (2, 2), (0, 2), (0, 0)]
    errors = []
    truth_errors = []
    lowest = up()
    for dx, dy in corners:
        tx, ty = start[0] + dx, start[1] + dy
        end = time.time() + 6.0
        while time.time() < end:
            gcs.pump(0.02)
            lowest = min(lowest, up())
            ex, ey, ez = tx - gcs.pos[0], ty - gcs.pos[1], start[2] - gcs.pos[2]
            vx, vy = ex, ey
            n = math.hypot(vx, vy)
            if n > 1.0:
                vx, vy = vx / n, vy / n
            gcs.send_velocity(vx, vy, max(-0.5, min(0.5, ez)))
        err = math.hypot(tx - gcs.pos[0], ty - gcs.pos[1])
        errors.append(err)
        tn = gcs.truth.ned()
        truth_err = math.hypot(start_truth[0] + dx - tn[0], start_truth[1] + dy - tn[1])
        truth_errors.append(truth_err)
        print(f"corner ({tx:.2f}, {ty:.2f}) error {err:.3f} m by the estimate, "
              f"{truth_err:.3f} m by the ground truth", flush=True)
        if err > 1.2:
            fail(f"corner ({tx:.1f}, {ty:.1f}) missed by {err:.2f} m, at {gcs.pos}")
    worst = max(errors)

    t_cmd = time.time()
    gcs.command(MAV.MAV_CMD_NAV_LAND, [0, 0, 0, math.nan, math.nan, math.nan, math.nan])
    # PX4 SIH reported on ground 8.2-9.3 s after the command from 0.6-0.8 m up (five fresh
    # starts, docs/px4.md); from 2.5 m it descends for longer: 20 s.
    gcs.wait("on ground", lambda: gcs.landed == MAV.MAV_LANDED_STATE_ON_GROUND, 20)
    measure["land_to_on_ground_s"] = time.time() - t_cmd
    gcs.wait("auto-disarm", lambda: not gcs.armed, 5)
    measure["land_to_disarm_s"] = time.time() - t_cmd
    crashes = [t for t in gcs.texts if t.startswith("Crash")]
    if crashes:
        fail(f"crash reported: {crashes}")
    print(f"landed and disarmed; worst corner error {worst:.3f} m", flush=True)
    print("CORNERS " + " ".join(f"{e:.3f}" for e in errors), flush=True)
    measure["square_lowest_truth_m"] = lowest
    measure["square_max_est_m"] = worst
    for i, (e, t) in enumerate(zip(errors, truth_errors)):
        measure[f"corner{i + 1}_est_m"] = e
        measure[f"corner{i + 1}_truth_m"] = t
    print("MEASURE " + " ".join(f"{k}={v:.3f}" for k, v in measure.items()), flush=True)
    print("OK", flush=True)


if __name__ == "__main__":
    main()
