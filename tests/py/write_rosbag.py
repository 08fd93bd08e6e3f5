#!/usr/bin/env python3
"""Writes a rosbag2 recording (MCAP storage, CDR) with an independent writer, the
`mcap-ros2-support` package, as `ros2 bag record -s mcap` stores one: /imu at 200 Hz, /scan at
10 Hz, /camera/depth/image_rect_raw (16UC1, 848 x 480) with /camera/depth/camera_info at 15 Hz,
/pose (PoseWithCovarianceStamped) at 30 Hz, and /tf_static, a topic the bridge does not read.
Stamps are a recording's: the system clock of a day in the past. A few messages are bad ones
(a NaN pose, a scan of another encoding than its beams say).

Usage: write_rosbag.py OUT.mcap [--seconds S]
Prints one JSON line: the messages written per topic, the first stamp.
"""

import argparse
import json
import math
import struct
import sys

from mcap_ros2.writer import Writer

SEP = "\n" + "=" * 80 + "\n"
HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id"
TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec"
VEC3 = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z"
QUAT = "MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w"
POINT = "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z"
POSE = "MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation"
POSECOV = "MSG: geometry_msgs/PoseWithCovariance\ngeometry_msgs/Pose pose\nfloat64[36] covariance"
ROI = ("MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\n"
       "uint32 width\nbool do_rectify")
TF = ("MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\n"
      "geometry_msgs/Transform transform")
TRANSFORM = "MSG: geometry_msgs/Transform\ngeometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation"

DEFS = {
    "sensor_msgs/msg/Imu": "\n".join([
        "std_msgs/Header header", "geometry_msgs/Quaternion orientation",
        "float64[9] orientation_covariance", "geometry_msgs/Vector3 angular_velocity",
        "float64[9] angular_velocity_covariance", "geometry_msgs/Vector3 linear_acceleration",
        "float64[9] linear_acceleration_covariance"]) + SEP + SEP.join([HEADER, TIME, QUAT, VEC3]),
    "sensor_msgs/msg/LaserScan": "\n".join([
        "std_msgs/Header header", "float32 angle_min", "float32 angle_max", "float32 angle_increment",
        "float32 time_increment", "float32 scan_time", "float32 range_min", "float32 range_max",
        "float32[] ranges", "float32[] intensities"]) + SEP + SEP.join([HEADER, TIME]),
    "sensor_msgs/msg/Image": "\n".join([
        "std_msgs/Header header", "uint32 height", "uint32 width", "string encoding",
        "uint8 is_bigendian", "uint32 step", "uint8[] data"]) + SEP + SEP.join([HEADER, TIME]),
    "sensor_msgs/msg/CameraInfo": "\n".join([
        "std_msgs/Header header", "uint32 height", "uint32 width", "string distortion_model",
        "float64[] d", "float64[9] k", "float64[9] r", "float64[12] p", "uint32 binning_x",
        "uint32 binning_y", "sensor_msgs/RegionOfInterest roi"]) + SEP + SEP.join([HEADER, TIME, ROI]),
    "geometry_msgs/msg/PoseWithCovarianceStamped": "\n".join([
        "std_msgs/Header header", "geometry_msgs/PoseWithCovariance pose"])
        + SEP + SEP.join([HEADER, TIME, POSECOV, POSE, POINT, QUAT]),
    "tf2_msgs/msg/TFMessage": "geometry_msgs/TransformStamped[] transforms"
        + SEP + SEP.join([TF, HEADER, TIME, TRANSFORM, VEC3, QUAT]),
}


def stamp(ns):
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--seconds", type=float, default=3.0)
    args = ap.parse_args()
    t0 = 1_766_000_000_000_000_000  # a day in the past, system clock
    written = {}
    with open(args.out, "wb") as f:
        w = Writer(f)
        schemas = {name: w.register_msgdef(name, text) for name, text in DEFS.items()}

        def put(topic, kind, msg, t):
            w.write_message(topic, schemas[kind], msg, log_time=t + 2_000_000, publish_time=t)
            written[topic] = written.get(topic, 0) + 1

        w_, h_ = 848, 480
        px = bytearray((2500).to_bytes(2, "little") * (w_ * h_))
        at = (240 * w_ + 424) * 2
        px[at:at + 2] = (800).to_bytes(2, "little")
        info = {"header": {"stamp": stamp(t0), "frame_id": "camera_depth_optical_frame"}, "height": h_,
                "width": w_, "distortion_model": "plumb_bob", "d": [0.0] * 5,
                "k": [420.0, 0, 424.0, 0, 420.0, 240.0, 0, 0, 1], "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                "p": [420.0, 0, 424.0, 0, 0, 420.0, 240.0, 0, 0, 0, 1, 0], "binning_x": 0, "binning_y": 0,
                "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}
        put("/tf_static", "tf2_msgs/msg/TFMessage", {"transforms": []}, t0)
        n_imu = int(args.seconds * 200)
        for i in range(n_imu):
            t = t0 + i * 5_000_000
            hdr = {"stamp": stamp(t), "frame_id": "imu_link"}
            put("/imu", "sensor_msgs/msg/Imu", {
                "header": hdr, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                "orientation_covariance": [-1.0] + [0.0] * 8,
                "angular_velocity": {"x": 0.0, "y": 0.0, "z": 0.1},
                "angular_velocity_covariance": [0.0] * 9,
                "linear_acceleration": {"x": 0.0, "y": 0.0, "z": 9.81},
                "linear_acceleration_covariance": [0.0] * 9}, t)
            if i % 20 == 0:
                n = 360
                ranges = [4.0] * n
                ranges[270] = 0.9  # ROS +90 degrees, the left
                ranges[0] = math.inf
                put("/scan", "sensor_msgs/msg/LaserScan", {
                    "header": {"stamp": stamp(t), "frame_id": "laser"}, "angle_min": -math.pi,
                    "angle_max": math.pi - 2 * math.pi / n, "angle_increment": 2 * math.pi / n,
                    "time_increment": 0.0, "scan_time": 0.1, "range_min": 0.15, "range_max": 12.0,
                    "ranges": ranges, "intensities": []}, t)
            if i % 13 == 0:
                info["header"]["stamp"] = stamp(t)
                put("/camera/depth/camera_info", "sensor_msgs/msg/CameraInfo", info, t)
                put("/camera/depth/image_rect_raw", "sensor_msgs/msg/Image", {
                    "header": {"stamp": stamp(t), "frame_id": "camera_depth_optical_frame"},
                    "height": h_, "width": w_, "encoding": "16UC1", "is_bigendian": 0,
                    "step": w_ * 2, "data": bytes(px)}, t)
            if i % 7 == 0:
                bad = i == 7 * 20
                x = float("nan") if bad else 0.01 * i
                cov = [0.0] * 36
                cov[0] = cov[7] = cov[14] = 0.0025
                put("/pose", "geometry_msgs/msg/PoseWithCovarianceStamped", {
                    "header": {"stamp": stamp(t), "frame_id": "map"},
                    "pose": {"pose": {"position": {"x": x, "y": 0.0, "z": 1.0},
                                      "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                             "covariance": cov}}, t)
        w.finish()
    print(json.dumps({"written": written, "first_stamp_ns": t0}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
