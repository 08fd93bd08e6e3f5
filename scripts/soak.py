#!/usr/bin/env python3
"""Soak test (issue 14; not in CI): the default mission flown back to back for at least
MINUTES, each flight by a new flight process against a new SITL process (`sar sitl`), as the
main job does. (One SITL kept up for every flight does not work: its simulated SLAM drift
keeps growing from its start, 1.4 m after three missions, and the third flight collided.)

For every flight it records, from things we did not write where it can:
- the flight process's max RSS and CPU (`/usr/bin/time -v`), and the SITL's RSS at the end;
- iceoryx2's shared-memory resources left on the machine (files under /dev/shm and
  /tmp/iceoryx2) after both processes exit;
- from the summary JSON: outcome, goals, collisions, records the logger dropped;
- from the MCAP log, read with the Python `mcap` package and `mcap-protobuf-support`:
  decisions (/loop/tick), tick numbers missing from the log, and missed decisions (a gap of
  more than 1.5 decision periods between two ticks while guiding).

Usage: scripts/soak.py [--minutes 30] [--instance 44] [--out DIR]
Needs a release build (`cargo build --release -p launcher -p flight`). Prints one row per
flight and a summary, and writes DIR/soak.json. Exits 0 when every flight succeeded with no
collision, no dropped record, no missed decision and no leaked iceoryx2 resource.
"""

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

# --help before the imports a fresh machine may not have yet: the header reads without them.
if sys.argv[1:2] in (["-h"], ["--help"]):
    print(__doc__)
    sys.exit(0)

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

ROOT = Path(__file__).resolve().parent.parent
SAR = ROOT / "target/release/sar"
FLIGHT = ROOT / "target/release/flight"
DECISION_PERIOD_NS = 20_000_000


def rss_kb(pid):
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def iox_resources():
    """Files iceoryx2 keeps for services and nodes."""
    n = 0
    shm = Path("/dev/shm")
    if shm.is_dir():
        n += sum(1 for p in shm.iterdir() if "iox2" in p.name)
    tmp = Path("/tmp/iceoryx2")
    if tmp.is_dir():
        n += sum(1 for _ in tmp.rglob("*"))
    return n


def log_figures(path):
    """Decisions, missing tick numbers, and missed decisions (while guiding, two ticks more
    than 1.5 periods apart) in a flight log; a missed decision whose IMU sample stamps are as
    far apart was the driver's (the SITL published late), not the loop's."""
    ticks, missing, missed, late_driver, last_n = 0, 0, 0, 0, 0
    imu_stamp = {}  # arrival time -> sample stamp, for the IMU samples that start decisions
    last = None  # (tick time, stamp of its IMU sample)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _s, ch, msg, m in reader.iter_decoded_messages(topics=["/loop/tick", "/imu"]):
            if ch.topic == "/imu":
                imu_stamp[msg.log_time] = m.stamp_ns
                continue
            ticks += 1
            missing += max(0, m.n - last_n - 1)
            last_n = m.n
            stamp = imu_stamp.get(m.t_ns) if m.imu else None
            if m.phase == 1 and last is not None and m.t_ns - last[0] > 1.5 * DECISION_PERIOD_NS:
                missed += 1
                if stamp is not None and last[1] is not None and stamp - last[1] > 1.5 * DECISION_PERIOD_NS:
                    late_driver += 1
            last = (m.t_ns, stamp)
    return ticks, missing, missed, late_driver


def fly(i, args, out):
    sitl = subprocess.Popen([str(SAR), "sitl", "--instance", str(args.instance)],
                            stdout=subprocess.DEVNULL,
                            stderr=open(out / f"sitl-{i:03d}.log", "w"))
    time.sleep(1.5)
    try:
        row = fly_against(i, args, out)
        row["sitl_rss_kb"] = rss_kb(sitl.pid)
    finally:
        sitl.send_signal(signal.SIGINT)
        try:
            sitl.wait(timeout=10)
        except subprocess.TimeoutExpired:
            sitl.kill()
    return row


def fly_against(i, args, out):
    summary = out / f"run-{i:03d}.json"
    cmd = ["/usr/bin/time", "-v", str(FLIGHT), "run", "--system-id", str(args.instance + 1),
           "--log-dir", str(out / "logs"), "--summary-json", str(summary)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    err = p.stderr
    max_rss = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", err).group(1))
    user = float(re.search(r"User time \(seconds\): ([\d.]+)", err).group(1))
    system = float(re.search(r"System time \(seconds\): ([\d.]+)", err).group(1))
    s = json.loads(summary.read_text()) if summary.exists() else {}
    log = s.get("log_path")
    ticks, missing, missed, late = log_figures(log) if log and Path(log).exists() else (0, -1, -1, -1)
    return {
        "run": i, "exit": p.returncode, "success": p.returncode == 0,
        "goals": f"{s.get('goals_reached')}/{s.get('goal_count')}",
        "collisions": s.get("collisions"), "dropped": s.get("log_dropped"),
        "flight_time_s": s.get("flight_time_s"), "max_rss_kb": max_rss,
        "cpu_s": round(user + system, 2), "ticks": ticks, "missing_ticks": missing,
        "missed_decisions": missed, "of_which_driver_late": late,
    }


def main():
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--instance", type=int, default=44)
    ap.add_argument("--out", type=Path, default=Path("/tmp/soak"))
    args = ap.parse_args()
    for exe in (SAR, FLIGHT):
        if not exe.exists():
            print(f"{exe} missing: cargo build --release -p launcher -p flight", file=sys.stderr)
            return 1
    args.out.mkdir(parents=True, exist_ok=True)
    iox_before = iox_resources()
    start, rows, i = time.monotonic(), [], 0
    while time.monotonic() - start < args.minutes * 60:
        i += 1
        row = fly(i, args, args.out)
        time.sleep(0.5)
        row["iox_after"] = iox_resources()
        row["elapsed_min"] = round((time.monotonic() - start) / 60, 1)
        rows.append(row)
        print(json.dumps(row), flush=True)
    time.sleep(1.0)
    iox_end = iox_resources()
    ok = [r for r in rows if r["success"] and r["collisions"] == 0]
    rss = [r["max_rss_kb"] for r in rows]
    srss = [r["sitl_rss_kb"] for r in rows if r["sitl_rss_kb"]]
    report = {
        "flights": len(rows), "succeeded": len(ok), "minutes": round((time.monotonic() - start) / 60, 1),
        "flight_max_rss_kb": {"first": rss[:1], "last": rss[-1:], "min": min(rss, default=0), "max": max(rss, default=0)},
        "sitl_rss_kb": {"first": srss[:1], "last": srss[-1:]},
        "dropped_records": sum(r["dropped"] or 0 for r in rows),
        "missing_ticks": sum(max(r["missing_ticks"], 0) for r in rows),
        "missed_decisions": sum(max(r["missed_decisions"], 0) for r in rows),
        "missed_because_driver_late": sum(max(r["of_which_driver_late"], 0) for r in rows),
        "iox_resources": {"before": iox_before,
                          "after_each_flight": sorted({r["iox_after"] for r in rows}), "end": iox_end},
    }
    (args.out / "soak.json").write_text(json.dumps({"report": report, "runs": rows}, indent=1))
    print(json.dumps(report, indent=1))
    clean = (len(ok) == len(rows) and rows and report["dropped_records"] == 0
             and report["missed_decisions"] == 0 and report["missing_ticks"] == 0
             and all(r["iox_after"] <= iox_before for r in rows) and iox_end <= iox_before)
    return 0 if clean else 1


if __name__ == "__main__":
    sys.exit(main())
