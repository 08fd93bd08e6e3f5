#!/usr/bin/env python3
"""Reads a vehicle's IMU, scan, depth image and SLAM pose samples off iceoryx2 with the iceoryx2 Python
binding, in the byte layout of perception/LAYOUT.md (ctypes): an independent reader of what a
driver (or the ROS 2 bridge) published.

Usage: read_samples.py --system-id N [--seconds S]
Prints one JSON line: per stream the count and the first sample's fields.
"""

import argparse
import ctypes
import json
import time

import iceoryx2 as iox2


class SampleHeader(ctypes.Structure):
    _fields_ = [("stamp_ns", ctypes.c_uint64), ("seq", ctypes.c_uint64)]


class ImuSample(ctypes.Structure):
    _fields_ = [("header", SampleHeader), ("accel_body_m_s2", ctypes.c_float * 3),
                ("gyro_body_rad_s", ctypes.c_float * 3)]

    @staticmethod
    def type_name():
        return "sar::ImuSample"


class LidarScan(ctypes.Structure):
    _fields_ = [("header", SampleHeader), ("angle_min_rad", ctypes.c_float),
                ("angle_increment_rad", ctypes.c_float), ("range_min_m", ctypes.c_float),
                ("range_max_m", ctypes.c_float), ("count", ctypes.c_uint32),
                ("reserved", ctypes.c_uint32), ("ranges_m", ctypes.c_float * 360)]

    @staticmethod
    def type_name():
        return "sar::LidarScan"


class DepthImage(ctypes.Structure):
    _fields_ = [("header", SampleHeader), ("width", ctypes.c_uint32), ("height", ctypes.c_uint32),
                ("fx", ctypes.c_float), ("fy", ctypes.c_float), ("cx", ctypes.c_float),
                ("cy", ctypes.c_float), ("depth_mm", ctypes.c_uint16 * 6912)]

    @staticmethod
    def type_name():
        return "sar::DepthImage"


class SlamPose(ctypes.Structure):
    _fields_ = [("header", SampleHeader), ("pos_ned_m", ctypes.c_float * 3),
                ("q_ned_from_body", ctypes.c_float * 4), ("quality", ctypes.c_float)]

    @staticmethod
    def type_name():
        return "sar::SlamPose"


def first_of(name, s):
    if name == "imu":
        return {"accel": list(s.accel_body_m_s2), "gyro": list(s.gyro_body_rad_s),
                "stamp_ns": s.header.stamp_ns}
    if name == "scan":
        return {"count": s.count, "angle_min_rad": s.angle_min_rad,
                "angle_increment_rad": s.angle_increment_rad, "ranges": list(s.ranges_m[:s.count])}
    if name.startswith("depth"):
        px = list(s.depth_mm[:s.width * s.height])
        counts = {}
        for d in px:
            counts[d] = counts.get(d, 0) + 1
        near = min((d for d in px if d != 0), default=0)
        return {"width": s.width, "height": s.height, "fx": s.fx, "fy": s.fy, "cx": s.cx,
                "cy": s.cy, "counts": {str(k): v for k, v in sorted(counts.items())},
                "near_index": px.index(near) if near else None}
    return {"pos": list(s.pos_ned_m), "q": list(s.q_ned_from_body), "quality": s.quality}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--system-id", type=int, required=True)
    ap.add_argument("--seconds", type=float, default=5.0)
    args = ap.parse_args()
    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
    subs = {}
    for name, t in [("imu", ImuSample), ("scan", LidarScan), ("depth_forward", DepthImage),
                    ("depth_down", DepthImage), ("slam_pose", SlamPose)]:
        svc = node.service_builder(iox2.ServiceName.new(f"sar/v{args.system_id}/{name}")) \
            .publish_subscribe(t).open_or_create()
        subs[name] = svc.subscriber_builder().create()
    out = {name: {"count": 0, "first": None} for name in subs}
    end = time.monotonic() + args.seconds
    while time.monotonic() < end:
        for name, sub in subs.items():
            while True:
                s = sub.receive()
                if s is None:
                    break
                v = s.payload().contents
                out[name]["count"] += 1
                if out[name]["first"] is None:
                    out[name]["first"] = first_of(name, v)
        time.sleep(0.002)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
