#!/usr/bin/env python3
"""Soak test (issue 14; not in CI): the default mission flown back to back against one SITL
process that stays up the whole time, for at least MINUTES.

For every flight it records, from things we did not write where it can:
- the flight process's max RSS and CPU (`/usr/bin/time -v`), and the SITL's RSS (/proc);
- iceoryx2's shared-memory resources left on the machine (files under /dev/shm and
  /tmp/iceoryx2) after the flight process exits;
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
    """Decisions, missing tick numbers and missed decisions (guiding) in a flight log."""
    ticks, missing, missed, last_n, last_t = 0, 0, 0, 0, None
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _s, _c, _m, tick in reader.iter_decoded_messages(topics=["/loop/tick"]):
            ticks += 1
            missing += max(0, tick.n - last_n - 1)
            last_n = tick.n
            if tick.phase == 1 and last_t is not None and tick.t_ns - last_t > 1.5 * DECISION_PERIOD_NS:
                missed += 1
            last_t = tick.t_ns
    return ticks, missing, missed


def fly(i, args, out):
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
    ticks, missing, missed = log_figures(log) if log and Path(log).exists() else (0, -1, -1)
    return {
        "run": i, "exit": p.returncode, "success": p.returncode == 0,
        "goals": f"{s.get('goals_reached')}/{s.get('goal_count')}",
        "collisions": s.get("collisions"), "dropped": s.get("log_dropped"),
        "flight_time_s": s.get("flight_time_s"), "max_rss_kb": max_rss,
        "cpu_s": round(user + system, 2), "ticks": ticks, "missing_ticks": missing,
        "missed_decisions": missed,
    }


def main():
    ap = argparse.ArgumentParser()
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
    sitl = subprocess.Popen([str(SAR), "sitl", "--instance", str(args.instance)],
                            stdout=subprocess.DEVNULL, stderr=open(args.out / "sitl.log", "w"))
    time.sleep(2.0)
    start, rows, i = time.monotonic(), [], 0
    iox_idle = iox_resources()  # the SITL's own services, while no flight runs
    try:
        while time.monotonic() - start < args.minutes * 60:
            i += 1
            row = fly(i, args, args.out)
            row["sitl_rss_kb"] = rss_kb(sitl.pid)
            row["iox_after"] = iox_resources()
            row["elapsed_min"] = round((time.monotonic() - start) / 60, 1)
            rows.append(row)
            print(json.dumps(row), flush=True)
            if sitl.poll() is not None:
                print("the SITL exited", file=sys.stderr)
                break
    finally:
        sitl.send_signal(signal.SIGINT)
        try:
            sitl.wait(timeout=10)
        except subprocess.TimeoutExpired:
            sitl.kill()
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
        "iox_resources": {"before": iox_before, "sitl_idle": iox_idle,
                          "after_each_flight": sorted({r["iox_after"] for r in rows}), "end": iox_end},
    }
    (args.out / "soak.json").write_text(json.dumps({"report": report, "runs": rows}, indent=1))
    print(json.dumps(report, indent=1))
    clean = (len(ok) == len(rows) and rows and report["dropped_records"] == 0
             and report["missed_decisions"] == 0 and report["missing_ticks"] == 0
             and len({r["iox_after"] for r in rows}) == 1 and iox_end <= iox_before)
    return 0 if clean else 1


if __name__ == "__main__":
    sys.exit(main())
