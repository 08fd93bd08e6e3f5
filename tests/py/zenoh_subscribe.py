#!/usr/bin/env python3
"""A ground-side Zenoh peer: subscribes to one vehicle's relayed sensor streams.

Zenoh's own Python binding (eclipse-zenoh), not ours: it connects to `--connect` (multicast
scouting off), subscribes to `sar/v{N}/*` for `--seconds`, and decodes every sample with the
byte layout of perception/LAYOUT.md (struct module, little-endian). Prints one JSON object:
per stream the count, the sequence numbers' gaps and steps back, the stamps' order, and the
fields it checked; `--user`/`--password` authenticate as the relay's key file says.
"""

import argparse
import json
import math
import struct
import sys
import threading
import time

import zenoh

HEADER = struct.Struct("<QQ")
SIZES = {
    "imu": 40,
    "scan": 40 + 4 * 360,
    "depth_forward": 40 + 2 * 96 * 72,
    "depth_down": 40 + 2 * 96 * 72,
    "depth_up": 40 + 2 * 96 * 72,
    "slam_pose": 48,
}


def check(stream, payload):
    """The fields this peer checks of one sample, or an error string."""
    if len(payload) != SIZES[stream]:
        return {"error": f"{len(payload)} bytes, layout {SIZES[stream]}"}
    stamp, seq = HEADER.unpack_from(payload, 0)
    out = {"stamp_ns": stamp, "seq": seq}
    if stream == "imu":
        ax, ay, az, gx, gy, gz = struct.unpack_from("<6f", payload, 16)
        out["accel_norm"] = math.sqrt(ax * ax + ay * ay + az * az)
    elif stream == "scan":
        _amin, inc, rmin, rmax, count, _res = struct.unpack_from("<4fII", payload, 16)
        out["count"] = count
        ranges = struct.unpack_from(f"<{count}f", payload, 40) if count <= 360 else ()
        out["ranges_ok"] = count <= 360 and inc > 0 and all(rmin <= r <= rmax for r in ranges)
    elif stream.startswith("depth"):
        w, h, fx, _fy, _cx, _cy = struct.unpack_from("<II4f", payload, 16)
        out["pixels"] = w * h
        out["fx"] = fx
    elif stream == "slam_pose":
        q = struct.unpack_from("<4f", payload, 28)
        out["q_norm"] = math.sqrt(sum(x * x for x in q))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--connect", required=True, help="tcp/ADDRESS:PORT of the relay")
    ap.add_argument("--system-id", type=int, default=1)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--user")
    ap.add_argument("--password")
    args = ap.parse_args()

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    if args.user is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(args.user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(args.password or ""))

    streams = {}
    lock = threading.Lock()
    prefix = f"sar/v{args.system_id}/"

    def on_sample(sample):
        key = str(sample.key_expr)
        stream = key[len(prefix):] if key.startswith(prefix) else None
        payload = bytes(sample.payload.to_bytes())
        with lock:
            s = streams.setdefault(
                stream or key,
                {"count": 0, "errors": [], "gaps": 0, "steps_back": 0, "stamps_back": 0,
                 "last_seq": None, "last_stamp": None, "first": None},
            )
            s["count"] += 1
            if stream not in SIZES:
                s["errors"].append("not a stream of this vehicle")
                return
            f = check(stream, payload)
            if "error" in f:
                s["errors"].append(f["error"])
                return
            if s["last_seq"] is not None:
                if f["seq"] > s["last_seq"] + 1:
                    s["gaps"] += f["seq"] - s["last_seq"] - 1
                elif f["seq"] <= s["last_seq"]:
                    s["steps_back"] += 1
                if f["stamp_ns"] < s["last_stamp"]:
                    s["stamps_back"] += 1
            s["last_seq"], s["last_stamp"] = f["seq"], f["stamp_ns"]
            if s["first"] is None:
                s["first"] = f

    opened = True
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as e:
        # A refused handshake may surface here or as silence, depending on timing.
        opened = False
        print(json.dumps({"opened": False, "error": str(e), "streams": {}}))
        return 0
    sub = session.declare_subscriber(prefix + "*", on_sample)
    time.sleep(args.seconds)
    sub.undeclare()
    session.close()
    with lock:
        for s in streams.values():
            s["errors"] = s["errors"][:5]
        print(json.dumps({"opened": opened, "streams": streams}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
