#!/usr/bin/env python3
"""Fault matrix (issue 14; not in CI): the default mission flown once per fault, each by a new
flight process (`flight run`) against a new SITL (`sar sitl --truth-log`), with the fault
injected from outside our code where it can be:

- bad samples: a Python iceoryx2 driver (the ctypes layout of perception/LAYOUT.md) publishes
  NaN, infinite and out-of-range scans, IMU samples and SLAM poses beside the SITL's good
  ones, and tries a scan layout one float longer;
- stalled streams, killed and restarted sensor publishers: `sar sitl --stall`,
  `--kill-sensors-at`, `--restart-sensors-after`;
- killed processes: SIGKILL from here (the flight process also restarted, airborne);
- the autopilot refusing OFFBOARD: the relay drops the setpoints, as PX4 refuses OFFBOARD
  without them;
- the allocation server: SIGKILL during a two-vehicle team mission;
- the MAVLink link (loss, blackout, delay): a UDP relay here between the SITL and the flight
  process, which is configured to listen behind it;
- the autopilot leaving OFFBOARD: a pymavlink GCS sends MAV_CMD_DO_SET_MODE (POSCTL, or Hold)
  to the SITL's GCS port;
- the disk filling up: the log directory is a small tmpfs.

Each row gives the outcome (finished, landed, hovering, or what is left), whether anything
collided (the SITL's truth), the time from the fault to a safe state (speed under 0.15 m/s for
1 s, or disarmed; from the truth log), and whether the log reads to its end (the Python `mcap`
reader with `mcap-protobuf-support`, tests/py/check_mcap.py --truncated-ok).

Usage: scripts/fault_matrix.py [--only NAME ...] [--out DIR] [--instance 50] [--jobs N]
Needs a release build (`cargo build --release -p launcher -p flight -p team`) and root for the
tmpfs row. Prints a Markdown table and writes DIR/fault_matrix.json.
"""

import argparse
import csv
import json
import math
import os
import random
import re
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SAR = ROOT / "target/release/sar"
FLIGHT = ROOT / "target/release/flight"
TEAM = ROOT / "target/release/team"
CHECK = ROOT / "tests/py/check_mcap.py"
FAULT_AT_S = 25.0  # after take-off (about 10 s), while guiding
TEAM_FAULT_AT_S = 12.0

STREAMS = ["imu", "scan", "depth_forward", "depth_down", "slam_pose", "depth_up"]
# SET_POSITION_TARGET_LOCAL_NED: without it the autopilot refuses OFFBOARD (PX4's rule).
SETPOINT_MSGID = 84

FAULTS = [
    ("none", {}),
    *[(f"{k} stalled {d} s", {"sitl_args": ["--stall", f"{k}:{FAULT_AT_S}:{d}"], "sitl_time": True})
      for k in STREAMS for d in (0.5, 5)],
    ("NaN, infinite and oversized scan samples, 5 s", {"bad": ("scan", 5.0)}),
    ("NaN, infinite and out-of-range IMU samples, 5 s", {"bad": ("imu", 5.0)}),
    ("NaN, infinite, out-of-range and non-unit SLAM poses, 5 s", {"bad": ("pose", 5.0)}),
    ("a scan driver with another layout (1 float more)", {"bad": ("layout", 5.0)}),
    ("sensor publishers killed", {"sitl_args": ["--kill-sensors-at", str(FAULT_AT_S)], "sitl_time": True}),
    ("sensor publishers killed, restarted after 1 s",
     {"sitl_args": ["--kill-sensors-at", str(FAULT_AT_S), "--restart-sensors-after", "1"], "sitl_time": True}),
    ("flight process SIGKILL", {"kill_flight": True}),
    ("flight process SIGKILL, restarted 0.5 s later (airborne)", {"kill_flight": True, "restart_flight": 0.5}),
    ("SITL SIGKILL", {"kill_sitl": True}),
    ("MAVLink link lost 1 s", {"relay": {"blackout_s": 1.0}}),
    ("MAVLink link lost 5 s", {"relay": {"blackout_s": 5.0}}),
    ("20 % datagram loss", {"relay": {"loss": 0.2}}),
    ("50 % datagram loss", {"relay": {"loss": 0.5}}),
    ("200 ms added delay", {"relay": {"delay_s": 0.2}}),
    ("autopilot refuses OFFBOARD (setpoints never reach it)", {"relay": {"drop_msgids": {SETPOINT_MSGID}}}),
    ("GCS asks for POSCTL without stick input (COM_RC_IN_MODE 4, as on PX4 SIH here)",
     {"gcs_mode": (3, 0)}),
    ("a pilot takes over: POSCTL with stick input (COM_RC_IN_MODE 0)", {"gcs_mode": (3, 0), "rc": True}),
    ("autopilot leaves OFFBOARD (GCS: Hold)", {"gcs_mode": (4, 3)}),
    ("disk full during logging (3 MiB tmpfs)", {"tmpfs_mib": 3}),
    ("allocation server killed (team mission, 2 vehicles)", {"team": True}),
]


class Relay(threading.Thread):
    """UDP relay: the SITL sends to `sitl_side`, the flight process listens on `flight_port`."""

    def __init__(self, sitl_side, flight_port, fault_at_ns, loss=0.0, blackout_s=0.0, delay_s=0.0,
                 drop_msgids=()):
        super().__init__(daemon=True)
        self.a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.a.bind(("127.0.0.1", sitl_side))
        self.b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.b.bind(("127.0.0.1", 0))
        self.flight = ("127.0.0.1", flight_port)
        self.sitl = None
        self.fault_at_ns, self.loss, self.blackout_s, self.delay_s = fault_at_ns, loss, blackout_s, delay_s
        self.queue = []  # (due, sock, data, addr)
        self.stop = False
        self.rng = random.Random(1)
        self.counts = {"passed": 0, "dropped": 0}
        self.drop_msgids = set(drop_msgids)

    def lost(self, now_ns):
        if self.loss and self.rng.random() < self.loss:
            return True
        if self.blackout_s:
            return self.fault_at_ns <= now_ns < self.fault_at_ns + self.blackout_s * 1e9
        return False

    def run(self):
        while not self.stop:
            r, _, _ = select.select([self.a, self.b], [], [], 0.005)
            now = time.monotonic_ns()
            for s in r:
                data, addr = s.recvfrom(65535)
                if s is self.a:
                    self.sitl = addr
                    out = (self.b, self.flight)
                elif self.sitl is not None:
                    out = (self.a, self.sitl)
                else:
                    continue
                if self.lost(now) or (s is self.b and msgid(data) in self.drop_msgids):
                    self.counts["dropped"] += 1
                    continue
                self.counts["passed"] += 1
                self.queue.append((now + int(self.delay_s * 1e9), out[0], data, out[1]))
            due = [q for q in self.queue if q[0] <= now]
            self.queue = [q for q in self.queue if q[0] > now]
            for _, sock, data, addr in due:
                sock.sendto(data, addr)


def msgid(datagram):
    """The message id of a datagram's first MAVLink frame (None if it is not one)."""
    if len(datagram) >= 10 and datagram[0] == 0xFD:
        return datagram[7] | datagram[8] << 8 | datagram[9] << 16
    if len(datagram) >= 6 and datagram[0] == 0xFE:
        return datagram[5]
    return None


def bad_samples(system_id, kind, seconds):
    """Publishes bad samples at 20 Hz on one of the vehicle's services, beside the SITL's good
    ones, cycling through the ways a sample can be bad; "layout" instead tries to open the
    scan service with a struct one float longer, as a driver built against another layout
    would. Returns a note."""
    import ctypes
    import iceoryx2 as iox2

    class Header(ctypes.Structure):
        _fields_ = [("stamp_ns", ctypes.c_uint64), ("seq", ctypes.c_uint64)]

    scan_fields = [("header", Header), ("angle_min_rad", ctypes.c_float),
                   ("angle_increment_rad", ctypes.c_float), ("range_min_m", ctypes.c_float),
                   ("range_max_m", ctypes.c_float), ("count", ctypes.c_uint32),
                   ("reserved", ctypes.c_uint32), ("ranges_m", ctypes.c_float * 360)]

    class Scan(ctypes.Structure):
        _fields_ = scan_fields

        @staticmethod
        def type_name():
            return "sar::LidarScan"

    class ScanOtherLayout(ctypes.Structure):
        _fields_ = scan_fields + [("extra", ctypes.c_float)]

        @staticmethod
        def type_name():
            return "sar::LidarScan"

    class Imu(ctypes.Structure):
        _fields_ = [("header", Header), ("accel_body_m_s2", ctypes.c_float * 3),
                    ("gyro_body_rad_s", ctypes.c_float * 3)]

        @staticmethod
        def type_name():
            return "sar::ImuSample"

    class Pose(ctypes.Structure):
        _fields_ = [("header", Header), ("pos_ned_m", ctypes.c_float * 3),
                    ("q_ned_from_body", ctypes.c_float * 4), ("quality", ctypes.c_float)]

        @staticmethod
        def type_name():
            return "sar::SlamPose"

    nan, inf = float("nan"), float("inf")

    def scan(k):
        s = Scan()
        s.angle_increment_rad = 2 * math.pi / 72
        s.range_min_m, s.range_max_m = 0.1, 12.0
        s.count = 72
        bad = [nan, inf, -1.0][k % 3]
        for i in range(72):
            s.ranges_m[i] = 5.0
        if k % 4 == 3:
            s.count = 100_000  # oversized
        else:
            s.ranges_m[k % 72] = bad
        return s

    def imu(k):
        s = Imu()
        s.accel_body_m_s2[:] = [0.0, 0.0, -9.81]
        s.accel_body_m_s2[k % 3] = [nan, inf, 1000.0][k % 3]
        s.gyro_body_rad_s[k % 3] = [0.0, -inf, 50.0][k % 3]
        return s

    def pose(k):
        s = Pose()
        s.pos_ned_m[:] = [1.0, 1.0, -1.5]
        s.q_ned_from_body[:] = [1.0, 0.0, 0.0, 0.0]
        s.quality = 1.0
        case = k % 5
        if case == 0:
            s.pos_ned_m[0] = nan
        elif case == 1:
            s.pos_ned_m[1] = inf
        elif case == 2:
            s.pos_ned_m[0] = 5.0e4  # past the 10 km bound
        elif case == 3:
            s.q_ned_from_body[:] = [0.5, 0.0, 0.0, 0.0]
        else:
            s.quality = 7.0
        return s

    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
    service_of = {"scan": "scan", "layout": "scan", "imu": "imu", "pose": "slam_pose"}
    ty = {"scan": Scan, "layout": ScanOtherLayout, "imu": Imu, "pose": Pose}[kind]
    make = {"scan": scan, "imu": imu, "pose": pose}.get(kind)
    name = iox2.ServiceName.new(f"sar/v{system_id}/{service_of[kind]}")
    # Keep the service handles for as long as the publisher publishes, and signal the stream's
    # event after each sample, as a driver does (perception/LAYOUT.md).
    try:
        service = node.service_builder(name).publish_subscribe(ty).open_or_create()
    except Exception as e:  # iceoryx2 refuses a type that does not match the service's
        return f"iceoryx2 refused the driver: {type(e).__name__} {e}".strip()
    if kind == "layout":
        return "iceoryx2 opened a service of another layout (a hole in the check)"
    pub = service.publisher_builder().create()
    event = node.service_builder(name).event().open_or_create()
    notifier = event.notifier_builder().create()
    end, k = time.monotonic() + seconds, 0
    while time.monotonic() < end:
        s = make(k)
        s.header.stamp_ns = time.monotonic_ns()
        s.header.seq = 10_000_000 + k
        sample = pub.loan_uninit()
        sample = sample.write_payload(s)
        sample.send()
        notifier.notify()
        k += 1
        time.sleep(0.05)
    return f"{k} bad {kind} samples sent"


def gcs_mode(instance, main, sub, rc=False):
    """A GCS (pymavlink) switches the autopilot to PX4 mode (main, sub); with `rc`, it first
    sets COM_RC_IN_MODE 0 (sticks present)."""
    from pymavlink import mavutil
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{14550 + instance}", source_system=255)
    if m.wait_heartbeat(timeout=10) is None:
        return "no heartbeat"
    if rc:
        m.mav.param_set_send(instance + 1, 1, b"COM_RC_IN_MODE", 0,
                             mavutil.mavlink.MAV_PARAM_TYPE_INT32)
        m.recv_match(type="PARAM_VALUE", blocking=True, timeout=3)
    m.mav.command_long_send(instance + 1, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0,
                            mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, 0, 0, 0, 0)
    ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
    return f"ack {ack.result}" if ack else "no ack"


def truth_figures(path, fault_ns):
    rows = []
    try:
        with open(path) as f:
            for r in csv.DictReader(f):
                rows.append((int(r["stamp_ns"]), float(r["north_m"]), float(r["east_m"]),
                             float(r["down_m"]), int(r["armed"]), int(r["crashes"])))
    except (OSError, ValueError, KeyError):
        return {"crashes": None, "safe_after_s": None, "end": "no truth"}
    if not rows:
        return {"crashes": None, "safe_after_s": None, "end": "no truth"}
    crashes = rows[-1][5]
    safe = None
    if fault_ns is not None:
        still_since = None
        for (t0, n0, e0, d0, _, _), (t1, n1, e1, d1, armed, _) in zip(rows, rows[1:]):
            if t1 < fault_ns:
                continue
            dt = max((t1 - t0) * 1e-9, 1e-3)
            speed = math.dist((n0, e0, d0), (n1, e1, d1)) / dt
            if not armed:
                safe = (t1 - fault_ns) * 1e-9
                break
            if speed < 0.15:
                still_since = still_since or t1
                if t1 - still_since >= 1e9:
                    safe = (still_since - fault_ns) * 1e-9
                    break
            else:
                still_since = None
    last = rows[-1]
    end = "disarmed" if not last[4] else f"armed at {-last[3]:.2f} m up"
    return {"crashes": crashes, "safe_after_s": safe, "end": end}


def log_check(log_dir):
    logs = sorted(Path(log_dir).glob("flight-*.mcap"))
    if not logs:
        return "no log"
    p = subprocess.run([sys.executable, str(CHECK), str(logs[-1]), "--truncated-ok",
                        "--faulted", "--min-duration", "1"], capture_output=True, text=True)
    line = next((l for l in p.stdout.splitlines() if l.startswith("{")), None)
    if p.returncode != 0 or line is None:
        return "does not read: " + (p.stdout.strip().splitlines() or ["?"])[-1][:80]
    rep = json.loads(line)
    return "reads to its end" if rep["complete"] else "reads to its last chunk (not finished)"


def outcome_of(s, t, spec):
    """Finished, landed, or hovering, from the flight summary and the truth's last row."""
    why = s.get("abort_reason")
    if s.get("landed_disarmed") and s.get("goals_reached") == s.get("goal_count") and not why:
        return "finished"
    if s.get("landed_disarmed"):
        return f"landed ({why or 'early'})"
    if t["end"] == "disarmed":
        return "landed (by the autopilot)" + (f"; flight: {why}" if why else "")
    if t["end"].startswith("armed"):
        return f"hovering, {t['end']}" + (f" ({why})" if why else "")
    return t["end"] + (f" ({why})" if why else "")


def run_team_fault(name, args, k):
    """A two-vehicle team mission on the team arena; the allocation server is SIGKILLed."""
    inst = args.instance + k
    out = args.out / f"{k:02d}"
    out.mkdir(parents=True, exist_ok=True)
    team_map = ROOT / "world/maps/team_arena.toml"
    truth = out / "truth.csv"
    sitl = subprocess.Popen([str(SAR), "sitl", "--instance", str(inst), "--vehicles", "2",
                             "--map", str(team_map), "--truth-log", str(truth)],
                            stdout=subprocess.DEVNULL, stderr=open(out / "sitl.log", "w"))
    port = 14750 + k
    ids = [inst + 1, inst + 2]
    server = subprocess.Popen([str(TEAM), "server", "--map", str(team_map), "--listen",
                               f"127.0.0.1:{port}", "--vehicles", ",".join(map(str, ids))],
                              stdout=subprocess.DEVNULL, stderr=open(out / "server.log", "w"))
    time.sleep(1.5)
    flights = []
    for sid in ids:
        flights.append(subprocess.Popen(
            [str(FLIGHT), "run", "--system-id", str(sid), "--map", str(team_map),
             "--team-server", f"127.0.0.1:{port}", "--log-dir", str(out / f"logs{sid}"),
             "--summary-json", str(out / f"summary{sid}.json")],
            stdout=open(out / f"flight{sid}.out", "w"), stderr=open(out / f"flight{sid}.err", "w")))
    # Early enough that tasks are left (the team arena's mission takes about 30 s).
    fault_ns = time.monotonic_ns() + int(TEAM_FAULT_AT_S * 1e9)
    time.sleep(TEAM_FAULT_AT_S)
    server.send_signal(signal.SIGKILL)
    for f in flights:
        try:
            f.wait(timeout=400)
        except subprocess.TimeoutExpired:
            f.kill()
    sitl.send_signal(signal.SIGINT)
    try:
        sitl.wait(timeout=10)
    except subprocess.TimeoutExpired:
        sitl.kill()
    outcomes, logs, goals = [], [], []
    for sid in ids:
        try:
            s = json.loads((out / f"summary{sid}.json").read_text())
        except (OSError, ValueError):
            s = {}
        outcomes.append(f"v{sid}: " + outcome_of(s, {"end": "?"}, {}))
        logs.append(log_check(out / f"logs{sid}"))
        goals.append(f"{s.get('goals_reached', '?')}/{s.get('goal_count', '?')}")
    crashes = re.findall(r"(\d+) crash\(es\)", (out / "sitl.log").read_text())
    return {
        "fault": name, "outcome": "; ".join(outcomes),
        "collided": any(int(c) > 0 for c in crashes), "safe_after_s": None,
        "log": "; ".join(sorted(set(logs))), "goals": ", ".join(goals),
        "flight_exit": [f.returncode for f in flights],
        "note": f"server killed {TEAM_FAULT_AT_S:.0f} s after the flights started",
        "fault_ns": fault_ns,
    }


def run_fault(name, spec, args, k):
    inst = args.instance + k
    sid = inst + 1
    out = args.out / f"{k:02d}"
    out.mkdir(parents=True, exist_ok=True)
    log_dir = out / "logs"
    mounted = False
    if spec.get("tmpfs_mib"):
        log_dir.mkdir(exist_ok=True)
        mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={spec['tmpfs_mib']}m",
                                  "tmpfs", str(log_dir)]).returncode == 0
    truth = out / "truth.csv"
    sitl_start_ns = time.monotonic_ns()
    sitl = subprocess.Popen([str(SAR), "sitl", "--instance", str(inst), "--truth-log", str(truth)]
                            + spec.get("sitl_args", []),
                            stdout=subprocess.DEVNULL, stderr=open(out / "sitl.log", "w"))
    time.sleep(1.5)
    cfg = (ROOT / "flight/config/default.toml").read_text()
    relay = None
    if "relay" in spec:
        flight_port = 15540 + inst
        cfg = cfg.replace('system_id = 1', f'system_id = {sid}')
        cfg = cfg.replace('mavlink_url = "udpin:127.0.0.1:14540"',
                          f'mavlink_url = "udpin:127.0.0.1:{flight_port}"')
        config = out / "flight.toml"
        config.write_text(cfg)
        cmd = [str(FLIGHT), "run", "--config", str(config)]
    else:
        cmd = [str(FLIGHT), "run", "--system-id", str(sid)]
    cmd += ["--log-dir", str(log_dir), "--summary-json", str(out / "summary.json")]
    start_ns = time.monotonic_ns()
    # SITL faults are timed on the simulation's clock, which started with the SITL.
    fault_ns = (sitl_start_ns if spec.get("sitl_time") else start_ns) + int(FAULT_AT_S * 1e9)
    if "relay" in spec:
        relay = Relay(14540 + inst, 15540 + inst, fault_ns, **spec["relay"])
        relay.start()
    flight = subprocess.Popen(cmd, stdout=open(out / "flight.out", "w"),
                              stderr=open(out / "flight.err", "w"))
    note = ""
    summary_path = out / "summary.json"
    if any(key in spec for key in ("bad", "kill_flight", "kill_sitl", "gcs_mode")):
        time.sleep(max(0.0, (fault_ns - time.monotonic_ns()) * 1e-9))
        if "bad" in spec:
            note = bad_samples(sid, *spec["bad"])
        elif spec.get("kill_flight"):
            flight.send_signal(signal.SIGKILL)
        elif spec.get("kill_sitl"):
            sitl.send_signal(signal.SIGKILL)
        elif spec.get("gcs_mode"):
            note = f"GCS set mode {spec['gcs_mode']}: " + gcs_mode(inst, *spec["gcs_mode"],
                                                                   rc=spec.get("rc", False))
    if spec.get("kill_flight") and spec.get("restart_flight") is not None:
        # A supervisor (systemd) starts the flight process again while the vehicle flies on.
        flight.wait()
        time.sleep(spec["restart_flight"])
        summary_path = out / "summary_restarted.json"
        cmd[cmd.index(str(out / "summary.json"))] = str(summary_path)
        flight = subprocess.Popen(cmd, stdout=open(out / "flight2.out", "w"),
                                  stderr=open(out / "flight2.err", "w"))
        note = "restarted; its log is the newest"
    elif spec.get("kill_flight"):
        # Nobody commands the vehicle now: give the autopilot's failsafe time to act.
        time.sleep(30)
    try:
        flight.wait(timeout=400)
    except subprocess.TimeoutExpired:
        flight.kill()
        note += " (flight process timed out)"
    if sitl.poll() is None:
        sitl.send_signal(signal.SIGINT)
        try:
            sitl.wait(timeout=10)
        except subprocess.TimeoutExpired:
            sitl.kill()
    if relay:
        relay.stop = True
        note = (note + f" relay passed {relay.counts['passed']}, dropped {relay.counts['dropped']}").strip()
    try:
        s = json.loads(summary_path.read_text())
    except (OSError, ValueError):
        s = {}
    t = truth_figures(truth, None if name == "none" else fault_ns)
    outcome = outcome_of(s, t, spec)
    if spec.get("kill_sitl"):
        # The truth ends with the SITL: there is no vehicle left to be anywhere.
        outcome = f"no vehicle left (the SITL is gone); flight process: {s.get('abort_reason')}"
    log = log_check(log_dir)
    if mounted:
        subprocess.run(["umount", str(log_dir)])
    return {
        "fault": name, "outcome": outcome, "collided": bool(t["crashes"]),
        "safe_after_s": None if t["safe_after_s"] is None else round(t["safe_after_s"], 1),
        "log": log, "goals": f"{s.get('goals_reached', '?')}/{s.get('goal_count', '?')}",
        "flight_exit": flight.returncode, "note": note,
    }


def main():
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--only", nargs="*")
    ap.add_argument("--out", type=Path, default=Path("/tmp/fault_matrix"))
    ap.add_argument("--instance", type=int, default=50)
    ap.add_argument("--jobs", type=int, default=1, help="rows flown at once")
    args = ap.parse_args()
    for exe in (SAR, FLIGHT, TEAM):
        if not exe.exists():
            print(f"{exe} missing: cargo build --release -p launcher -p flight -p team",
                  file=sys.stderr)
            return 1
    args.out.mkdir(parents=True, exist_ok=True)
    chosen = [(k, name, spec) for k, (name, spec) in enumerate(FAULTS)
              if not args.only or any(o in name for o in args.only)]

    def one(item):
        k, name, spec = item
        row = run_team_fault(name, args, k) if spec.get("team") else run_fault(name, spec, args, k)
        print(json.dumps(row), flush=True)
        return row

    # Rows are independent (own instance, ports, services); a few at once fit on 2 cores.
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(pool.map(one, chosen))
    (args.out / "fault_matrix.json").write_text(json.dumps(rows, indent=1))
    print("\n| fault | outcome | collided | safe after | goals | log | note |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        safe = "-" if r["safe_after_s"] is None else f"{r['safe_after_s']} s"
        print(f"| {r['fault']} | {r['outcome']} | {'yes' if r['collided'] else 'no'} | {safe} "
              f"| {r['goals']} | {r['log']} | {r['note']} |")
    return 0 if all(not r["collided"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
