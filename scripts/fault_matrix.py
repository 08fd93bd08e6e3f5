#!/usr/bin/env python3
"""Fault matrix (issue 14; not in CI): the default mission flown once per fault, each by a new
flight process (`flight run`) against a new SITL (`sar sitl --truth-log`), with the fault
injected from outside our code where it can be:

- bad samples: a Python iceoryx2 driver (the ctypes layout of perception/LAYOUT.md) publishes
  NaN and oversized scans on the vehicle's scan service beside the SITL's good ones;
- killed processes: SIGKILL from here; the sensor publishers: `sar sitl --kill-sensors-at`;
- the MAVLink link (loss, blackout, delay): a UDP relay here between the SITL and the flight
  process, which is configured to listen behind it;
- the autopilot leaving OFFBOARD: a pymavlink GCS sends MAV_CMD_DO_SET_MODE (POSCTL) to the
  SITL's GCS port;
- the disk filling up: the log directory is a small tmpfs.

Each row gives the outcome (finished, landed, hovering, or what is left), whether anything
collided (the SITL's truth), the time from the fault to a safe state (speed under 0.15 m/s for
1 s, or disarmed; from the truth log), and whether the log reads to its end (the Python `mcap`
reader with `mcap-protobuf-support`, tests/py/check_mcap.py --truncated-ok).

Usage: scripts/fault_matrix.py [--only NAME ...] [--out DIR] [--instance 50]
Needs a release build (`cargo build --release -p launcher -p flight`) and root for the tmpfs
row. Prints a Markdown table and writes DIR/fault_matrix.json.
"""

import argparse
import csv
import json
import math
import os
import random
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
CHECK = ROOT / "tests/py/check_mcap.py"
FAULT_AT_S = 25.0  # after take-off (about 10 s), while guiding

FAULTS = [
    ("none", {}),
    ("NaN and oversized scan samples, 5 s", {"bad_scan": 5.0}),
    ("sensor publishers killed", {"sitl_args": ["--kill-sensors-at", str(FAULT_AT_S)]}),
    ("flight process SIGKILL", {"kill_flight": True}),
    ("SITL SIGKILL", {"kill_sitl": True}),
    ("MAVLink link lost 1 s", {"relay": {"blackout_s": 1.0}}),
    ("MAVLink link lost 5 s", {"relay": {"blackout_s": 5.0}}),
    ("20 % datagram loss", {"relay": {"loss": 0.2}}),
    ("50 % datagram loss", {"relay": {"loss": 0.5}}),
    ("200 ms added delay", {"relay": {"delay_s": 0.2}}),
    ("autopilot leaves OFFBOARD (GCS: POSCTL)", {"gcs_mode": True}),
    ("disk full during logging (3 MiB tmpfs)", {"tmpfs_mib": 3}),
]


class Relay(threading.Thread):
    """UDP relay: the SITL sends to `sitl_side`, the flight process listens on `flight_port`."""

    def __init__(self, sitl_side, flight_port, fault_at_ns, loss=0.0, blackout_s=0.0, delay_s=0.0):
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
                if self.lost(now):
                    self.counts["dropped"] += 1
                    continue
                self.counts["passed"] += 1
                self.queue.append((now + int(self.delay_s * 1e9), out[0], data, out[1]))
            due = [q for q in self.queue if q[0] <= now]
            self.queue = [q for q in self.queue if q[0] > now]
            for _, sock, data, addr in due:
                sock.sendto(data, addr)


def bad_scans(system_id, seconds):
    """Publishes NaN and oversized scans at 20 Hz on the vehicle's scan service."""
    import ctypes
    import iceoryx2 as iox2

    class Header(ctypes.Structure):
        _fields_ = [("stamp_ns", ctypes.c_uint64), ("seq", ctypes.c_uint64)]

    class Scan(ctypes.Structure):
        _fields_ = [("header", Header), ("angle_min_rad", ctypes.c_float),
                    ("angle_increment_rad", ctypes.c_float), ("range_min_m", ctypes.c_float),
                    ("range_max_m", ctypes.c_float), ("count", ctypes.c_uint32),
                    ("reserved", ctypes.c_uint32), ("ranges_m", ctypes.c_float * 360)]

        @staticmethod
        def type_name():
            return "sar::LidarScan"

    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
    name = iox2.ServiceName.new(f"sar/v{system_id}/scan")
    # Keep the service handles for as long as the publisher publishes, and signal the stream's
    # event after each sample, as a driver does (perception/LAYOUT.md).
    service = node.service_builder(name).publish_subscribe(Scan).open_or_create()
    pub = service.publisher_builder().create()
    event = node.service_builder(name).event().open_or_create()
    notifier = event.notifier_builder().create()
    end, k = time.monotonic() + seconds, 0
    while time.monotonic() < end:
        s = Scan()
        s.header.stamp_ns = time.monotonic_ns()
        s.header.seq = 10_000_000 + k
        s.angle_increment_rad = 2 * math.pi / 72
        s.range_min_m, s.range_max_m = 0.1, 12.0
        s.count = 72 if k % 2 == 0 else 100_000
        for i in range(72):
            s.ranges_m[i] = float("nan") if k % 2 == 0 else 5.0
        sample = pub.loan_uninit()
        sample = sample.write_payload(s)
        sample.send()
        notifier.notify()
        k += 1
        time.sleep(0.05)
    return k


def gcs_posctl(instance):
    """A GCS (pymavlink) switches the autopilot to POSCTL."""
    from pymavlink import mavutil
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{14550 + instance}", source_system=255)
    if m.wait_heartbeat(timeout=10) is None:
        return "no heartbeat"
    m.mav.command_long_send(instance + 1, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0,
                            mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3, 0, 0, 0, 0, 0)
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
                        "--min-duration", "1"], capture_output=True, text=True)
    line = next((l for l in p.stdout.splitlines() if l.startswith("{")), None)
    if p.returncode != 0 or line is None:
        return "does not read: " + (p.stdout.strip().splitlines() or ["?"])[-1][:80]
    rep = json.loads(line)
    return "reads to its end" if rep["complete"] else "reads to its last chunk (not finished)"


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
    fault_ns = start_ns + int(FAULT_AT_S * 1e9)
    if "relay" in spec:
        relay = Relay(14540 + inst, 15540 + inst, fault_ns, **spec["relay"])
        relay.start()
    flight = subprocess.Popen(cmd, stdout=open(out / "flight.out", "w"),
                              stderr=open(out / "flight.err", "w"))
    note = ""
    if any(key in spec for key in ("bad_scan", "kill_flight", "kill_sitl", "gcs_mode")):
        time.sleep(max(0.0, (fault_ns - time.monotonic_ns()) * 1e-9))
        if "bad_scan" in spec:
            note = f"{bad_scans(sid, spec['bad_scan'])} bad scans sent"
        elif spec.get("kill_flight"):
            flight.send_signal(signal.SIGKILL)
        elif spec.get("kill_sitl"):
            sitl.send_signal(signal.SIGKILL)
        elif spec.get("gcs_mode"):
            note = "GCS set POSCTL: " + gcs_posctl(inst)
    if spec.get("kill_flight"):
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
        s = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        s = {}
    t = truth_figures(truth, None if name == "none" else fault_ns)
    if s.get("landed_disarmed") and s.get("goals_reached") == s.get("goal_count") and not s.get("abort_reason"):
        outcome = "finished"
    elif s.get("landed_disarmed"):
        outcome = f"landed ({s.get('abort_reason') or 'early'})"
    elif t["end"] == "disarmed":
        outcome = "landed (by the autopilot)" if spec.get("kill_flight") else "disarmed"
    else:
        outcome = t["end"] + ("" if flight.returncode is not None else "")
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
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", nargs="*")
    ap.add_argument("--out", type=Path, default=Path("/tmp/fault_matrix"))
    ap.add_argument("--instance", type=int, default=50)
    args = ap.parse_args()
    for exe in (SAR, FLIGHT):
        if not exe.exists():
            print(f"{exe} missing: cargo build --release -p launcher -p flight", file=sys.stderr)
            return 1
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for k, (name, spec) in enumerate(FAULTS):
        if args.only and not any(o in name for o in args.only):
            continue
        row = run_fault(name, spec, args, k)
        rows.append(row)
        print(json.dumps(row), flush=True)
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
