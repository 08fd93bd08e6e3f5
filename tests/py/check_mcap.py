#!/usr/bin/env python3
"""Reads a flight log with the independent Python `mcap` package and checks what it holds.

Usage: check_mcap.py FILE [--truncated-ok] [--faulted] [--min-duration S]
(--faulted: a flight under a fault may lack topics (it ended before guiding) and stream rates
(a sensor stalled); every message there is must still decode, with the expected schema)
Prints one JSON object (topics, schemas, counts, duration, outcome, the last SLAM pose, the
events' kinds) and exits 0 when the
expected channels are there with Foxglove schemas in protobuf, every message of every channel
decodes with `mcap-protobuf-support` (from the descriptors in the file), and counts are
plausible; 1 otherwise.
"""

import argparse
import json
import sys

from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

EXPECTED = {
    "/scan": "foxglove.LaserScan",
    "/depth/forward": "foxglove.RawImage",
    "/depth/forward/calibration": "foxglove.CameraCalibration",
    "/depth/down": "foxglove.RawImage",
    "/depth/up": "foxglove.RawImage",
    "/slam/pose": "foxglove.PoseInFrame",
    "/tf": "foxglove.FrameTransform",
    "/imu": "imu.Imu",
    "/sensors/scan": "scansample.ScanSample",
    "/sensors/pose": "posesample.PoseSample",
    "/estimate": "estimate.Estimate",
    "/estimate/altitude": "altitude.Altitude",
    "/policy/input": "policyinput.PolicyInput",
    "/policy/output": "action.Action",
    "/setpoint": "setpoint.Setpoint",
    "/vehicle/telemetry": "telemetry.Telemetry",
    "/loop/tick": "tick.Tick",
    "/events": "foxglove.Log",
    "/map": "foxglove.SceneUpdate",
    "/mission/plan": "foxglove.SceneUpdate",
}


def read_stream(path):
    """Reads records in file order, stopping at the first damaged one (an unfinished chunk)."""
    schemas, channels, counts, times, events = {}, {}, {}, [], []
    last_pose = None
    decoders, factory = {}, DecoderFactory()
    complete = True
    with open(path, "rb") as f:
        try:
            for r in StreamReader(f, skip_magic=False).records:
                if isinstance(r, Schema):
                    schemas[r.id] = r
                elif isinstance(r, Channel):
                    channels[r.id] = r
                    decoders[r.id] = factory.decoder_for(r.message_encoding, schemas.get(r.schema_id))
                elif isinstance(r, Message):
                    ch = channels[r.channel_id]
                    counts[ch.topic] = counts.get(ch.topic, 0) + 1
                    times.append(r.log_time)
                    # Every message of every channel must decode with the file's descriptors.
                    msg = decoders[r.channel_id](r.data)
                    if ch.topic == "/events":
                        events.append({"kind": msg.name, "text": msg.message})
                    elif ch.topic == "/slam/pose":
                        p = msg.pose.position
                        last_pose = [p.x, p.y, p.z]
        except Exception as e:  # noqa: BLE001 - the reader raises various errors on truncation
            complete = False
            print(f"stream ended early: {type(e).__name__}: {e}", file=sys.stderr)
    topics = {c.topic: schemas[c.schema_id].name for c in channels.values() if c.schema_id in schemas}
    encodings = {c.topic: (c.message_encoding, schemas[c.schema_id].encoding)
                 for c in channels.values() if c.schema_id in schemas}
    return topics, encodings, counts, times, events, complete, last_pose


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("file")
    ap.add_argument("--truncated-ok", action="store_true")
    ap.add_argument("--faulted", action="store_true")
    ap.add_argument("--min-duration", type=float, default=5.0)
    args = ap.parse_args()
    topics, encodings, counts, times, events, complete, last_pose = read_stream(args.file)
    if complete:
        # A finished file also has a summary section that the seeking reader uses.
        with open(args.file, "rb") as f:
            summary = make_reader(f).get_summary()
        if summary is None or summary.statistics is None:
            print("FAIL: finished file without summary statistics")
            return 1
        if summary.statistics.message_count != sum(counts.values()):
            print("FAIL: summary message count disagrees with the records")
            return 1
    duration = (max(times) - min(times)) / 1e9 if times else 0.0
    outcome = next((e["text"] for e in reversed(events) if e.get("kind") == "outcome"), None)
    report = {"complete": complete, "duration_s": duration, "counts": counts, "outcome": outcome,
              "goals": [e["text"] for e in events if e.get("kind") == "goal_reached"],
              # Where the SITL's SLAM pose last put the vehicle (the log's frame, metres).
              "last_slam_pose_m": last_pose,
              "events": [e["kind"] for e in events]}
    print(json.dumps(report))
    if not complete and not args.truncated_ok:
        print("FAIL: file is not finished")
        return 1
    for topic, schema in EXPECTED.items():
        if topics.get(topic) is None and args.faulted:
            continue
        if topics.get(topic) != schema:
            print(f"FAIL: {topic} has schema {topics.get(topic)}, expected {schema}")
            return 1
        if encodings[topic] != ("protobuf", "protobuf"):
            print(f"FAIL: {topic} encodings {encodings[topic]}")
            return 1
    if duration < args.min_duration:
        print(f"FAIL: duration {duration:.1f} s")
        return 1
    # Plausible counts for the duration: scan ~10 Hz, pose ~30 Hz, setpoints up to 50 Hz.
    rate = lambda t: counts.get(t, 0) / max(duration, 1e-9)  # noqa: E731
    if args.faulted:
        pass
    elif not (5 <= rate("/scan") <= 12):
        print(f"FAIL: scan rate {rate('/scan'):.1f} Hz")
        return 1
    elif not (15 <= rate("/slam/pose") <= 35):
        print(f"FAIL: pose rate {rate('/slam/pose'):.1f} Hz")
        return 1
    if counts.get("/map", 0) != 1:
        print("FAIL: map not written once")
        return 1
    print("OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
