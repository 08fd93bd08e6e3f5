#!/usr/bin/env python3
"""MAVSDK (the native `mavsdk` 4.x binding) flies the stand-in vehicle as it would fly PX4.

Checks what MAVSDK derives from the vehicle's telemetry: a PX4 quadrotor autopilot, health all
ok and armable, flight modes, landed and in-air state; then arms, takes off, flies offboard
velocity commands, then MAVSDK's offboard position square (four 2 m legs, 6 s each), lands and
waits for the disarm. Exits 0 and prints OK on success.

The take-off height is checked on the ground truth of the display link (udpin 19410+i, read
with pymavlink beside MAVSDK), as in `gcs_sequence.py`: PX4 SIH's estimate is off by up to
0.6 m after the climb. One `MEASURE` line carries the measured quantities.
"""

import math
import sys
import time

from display_truth import Truth
from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.offboard import Offboard, PositionNedYaw, VelocityBodyYawspeed
from mavsdk.plugins.telemetry import Telemetry


def fail(msg):
    print(f"FAIL: {msg}", flush=True)
    sys.exit(1)


def wait(what, pred, timeout):
    end = time.time() + timeout
    while time.time() < end:
        if pred():
            return
        time.sleep(0.05)
    fail(f"timed out waiting for {what}")


def main():
    instance = int(sys.argv[1]) if len(sys.argv) > 1 else 0
    truth = Truth(instance)
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
    m.add_any_connection(f"udpin://127.0.0.1:{14540 + instance}")
    system = m.first_autopilot(10.0)
    if system is None:
        fail("no autopilot found")
    if system.get_system_id() != instance + 1:
        fail(f"system id {system.get_system_id()}")
    print(f"autopilot {system.autopilot_type()!r}, vehicle {system.vehicle_type()!r}", flush=True)
    if "PX4" not in repr(system.autopilot_type()).upper() and int(system.autopilot_type()) != 1:
        fail(f"not seen as PX4: {system.autopilot_type()!r}")
    t, a, o = Telemetry(system), Action(system), Offboard(system)
    wait("health all ok", t.health_all_ok, 10)
    h = t.health()
    if not (h.is_local_position_ok and h.is_home_position_ok and h.is_armable):
        fail(f"health {h}")
    wait("on ground", lambda: not t.in_air() and int(t.landed_state()) == 1, 5)
    print(f"health ok: {h}", flush=True)

    wait("ground truth on the display link", lambda: not math.isnan(truth.up_m()), 5)
    a.set_takeoff_altitude(1.5)
    a.arm()
    wait("armed", t.armed, 3)
    t_cmd = time.time()
    a.takeoff()
    # PX4 says the take-off is done by switching to HOLD; the height is checked on the
    # ground truth, with the ground station's bound (within 1.2 m of the 1.5 m asked for,
    # within 5 s of HOLD; gcs_sequence.py says why).
    wait("take-off done (HOLD in air)", lambda: t.in_air()
         and "HOLD" in repr(t.flight_mode()).upper(), 15)
    hold_s = time.time() - t_cmd
    wait("take-off height by the ground truth", lambda: 0.3 < truth.up_m() < 2.7, 5)
    time.sleep(1.0)
    est_up = -t.position_velocity_ned().position.down_m
    truth_up = truth.up_m()
    print(f"took off to {est_up:.2f} m by the estimate, {truth_up:.2f} m by the ground truth",
          flush=True)

    # MAVSDK's standard sequence as shipped: one setpoint, then start() (PX4 accepts OFFBOARD
    # once a setpoint arrived within COM_OF_LOSS_T).
    o.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
    t_cmd = time.time()
    o.start()
    wait("OFFBOARD", lambda: "OFFBOARD" in repr(t.flight_mode()).upper(), 3)
    offboard_s = time.time() - t_cmd
    north0 = t.position_velocity_ned().position.north_m
    o.set_velocity_body(VelocityBodyYawspeed(1.0, 0.0, 0.0, 0.0))
    time.sleep(2.0)
    vel = t.position_velocity_ned().velocity
    speed = math.hypot(vel.north_m_s, vel.east_m_s)
    o.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
    time.sleep(2.5)
    moved = t.position_velocity_ned().position.north_m - north0
    # The same bound on every backend. PX4 SIH covers 1.3-1.8 m here, but its fresh starts
    # repeat nearly the same estimate errors (SIH is deterministic); the stand-in draws its
    # velocity error anew per seed (0.16 m/s over these 4.5 s: some 0.7 m either way), so the
    # bound catches a command that did nothing, went the wrong way or ran away, not the wander.
    if not 0.2 < moved < 4.5:
        fail(f"2 s at 1 m/s moved {moved:.2f} m")
    # The reported speed at the end of the command: the velocity loop closes on the estimate,
    # so it meets the command on both backends (PX4 SIH: about 0.8 m/s), whatever the drift.
    if not 0.5 < speed < 1.5:
        fail(f"reported {speed:.2f} m/s after 2 s at 1 m/s")
    print(f"offboard: moved {moved:.2f} m north", flush=True)

    # The offboard square as MAVSDK's position example flies it: position setpoints, one
    # corner after another, heading kept. The corner error is the distance left after 6 s, by
    # the vehicle's estimate (what a client sees) and by the ground truth; 1.2 m, more than
    # half a leg, catches a leg that went wrong, not the estimate's wander (the ground
    # station's bound, gcs_sequence.py).
    p0 = t.position_velocity_ned().position
    truth0 = truth.ned()
    yaw_deg = t.attitude_euler().yaw_deg
    measure = {}
    for i, (dn, de) in enumerate([(2, 0), (2, 2), (0, 2), (0, 0)]):
        target = (p0.north_m + dn, p0.east_m + de)
        o.set_position_ned(PositionNedYaw(target[0], target[1], p0.down_m, yaw_deg))
        time.sleep(6.0)
        p = t.position_velocity_ned().position
        err = math.hypot(target[0] - p.north_m, target[1] - p.east_m)
        tn = truth.ned()
        truth_err = math.hypot(truth0[0] + dn - tn[0], truth0[1] + de - tn[1])
        print(f"corner ({target[0]:.2f}, {target[1]:.2f}) error {err:.3f} m by the estimate, "
              f"{truth_err:.3f} m by the ground truth", flush=True)
        if err > 1.2:
            fail(f"corner {i + 1} missed by {err:.2f} m by the estimate")
        measure[f"corner{i + 1}_est_m"] = err
        measure[f"corner{i + 1}_truth_m"] = truth_err
    measure["square_max_est_m"] = max(measure[f"corner{i}_est_m"] for i in range(1, 5))
    o.stop()
    a.land()
    wait("LAND", lambda: "LAND" in repr(t.flight_mode()).upper(), 3)
    wait("on ground", lambda: not t.in_air(), 10)
    wait("auto-disarm", lambda: not t.armed(), 5)
    print(f"MEASURE takeoff_to_hold_s={hold_s:.3f} takeoff_est_m={est_up:.3f} "
          f"takeoff_truth_m={truth_up:.3f} offboard_in_mode_s={offboard_s:.3f} moved_m={moved:.3f} speed_m_s={speed:.3f} "
          + " ".join(f"{k}={v:.3f}" for k, v in measure.items()), flush=True)
    print("OK", flush=True)


if __name__ == "__main__":
    main()
