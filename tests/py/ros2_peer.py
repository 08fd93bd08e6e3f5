#!/usr/bin/env python3
"""A ROS 2 peer on Eclipse Cyclone DDS (the `cyclonedds` package: the DDS of ROS 2's
rmw_cyclonedds), with no ROS installation: hand-built messages of each sensor type with ROS 2's
names on the wire (`rt/` topics, `pkg::msg::dds_::Name_` types, CDR as rmw_cyclonedds writes
it, XCDR1), and a reader of the vehicle's state topics.

Usage: ros2_peer.py --domain D [--seconds S] [--rate HZ] [--bad]
       ros2_peer.py --domain D --relay PREFIX [--seconds S]
Publishes for S seconds at HZ: /imu, /scan, /camera/depth/image_rect_raw (848 x 480 16UC1)
with /camera/depth/camera_info, /down/depth/image_rect_raw (32FC1 metres) with its info,
/pose (PoseWithCovarianceStamped, ENU). With --bad, one message of each bad kind half-way
(wrong encoding, sizes that disagree, an image far too large, a NaN pose, a scan without
beams, a stamp from the past). Reads /sar/odometry, /sar/setpoint and /diagnostics. Prints one
JSON line: what it sent, what it read.

With --relay PREFIX [--bad-at S] it is the node in the middle of a flight through ROS 2: it decodes every
message of PREFIX/imu, PREFIX/scan, PREFIX/camera/depth/{image_rect_raw,camera_info},
PREFIX/down/depth/{...} and PREFIX/pose (PoseStamped) and publishes it again, unchanged, under
the driver-style name without the prefix, until SIGTERM or S seconds; then prints the counts.
--bad-at S sends one message of each bad kind (as --bad does) S seconds in, mid-flight.
"""

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field

# This host only: unicast discovery to 127.0.0.1, no multicast.
os.environ.setdefault("CYCLONEDDS_URI", """<CycloneDDS><Domain id="any"><General>
<Interfaces><NetworkInterface address="127.0.0.1"/></Interfaces>
<AllowMulticast>false</AllowMulticast></General><Discovery>
<ParticipantIndex>auto</ParticipantIndex><MaxAutoParticipantIndex>30</MaxAutoParticipantIndex>
<Peers><Peer address="127.0.0.1"/></Peers></Discovery></Domain></CycloneDDS>""")

from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float32, float64, int32, sequence, uint8, uint32
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32 = 0
    nanosec: uint32 = 0


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0
    w: float64 = 1.0


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Vector3 = field(default_factory=Vector3)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose = field(default_factory=Pose)
    covariance: array[float64, 36] = field(default_factory=lambda: [0.0] * 36)


@dataclass
class PoseWithCovarianceStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovarianceStamped_"):
    header: Header = field(default_factory=Header)
    pose: PoseWithCovariance = field(default_factory=PoseWithCovariance)


@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    linear: Vector3 = field(default_factory=Vector3)
    angular: Vector3 = field(default_factory=Vector3)


@dataclass
class TwistWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::TwistWithCovariance_"):
    twist: Twist = field(default_factory=Twist)
    covariance: array[float64, 36] = field(default_factory=lambda: [0.0] * 36)


@dataclass
class TwistStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TwistStamped_"):
    header: Header = field(default_factory=Header)
    twist: Twist = field(default_factory=Twist)


@dataclass
class Odometry(IdlStruct, typename="nav_msgs::msg::dds_::Odometry_"):
    header: Header = field(default_factory=Header)
    child_frame_id: str = ""
    pose: PoseWithCovariance = field(default_factory=PoseWithCovariance)
    twist: TwistWithCovariance = field(default_factory=TwistWithCovariance)


@dataclass
class Imu(IdlStruct, typename="sensor_msgs::msg::dds_::Imu_"):
    header: Header = field(default_factory=Header)
    orientation: Quaternion = field(default_factory=Quaternion)
    orientation_covariance: array[float64, 9] = field(default_factory=lambda: [-1.0] + [0.0] * 8)
    angular_velocity: Vector3 = field(default_factory=Vector3)
    angular_velocity_covariance: array[float64, 9] = field(default_factory=lambda: [0.0] * 9)
    linear_acceleration: Vector3 = field(default_factory=Vector3)
    linear_acceleration_covariance: array[float64, 9] = field(default_factory=lambda: [0.0] * 9)


@dataclass
class LaserScan(IdlStruct, typename="sensor_msgs::msg::dds_::LaserScan_"):
    header: Header = field(default_factory=Header)
    angle_min: float32 = 0.0
    angle_max: float32 = 0.0
    angle_increment: float32 = 0.0
    time_increment: float32 = 0.0
    scan_time: float32 = 0.0
    range_min: float32 = 0.0
    range_max: float32 = 0.0
    ranges: sequence[float32] = field(default_factory=list)
    intensities: sequence[float32] = field(default_factory=list)


@dataclass
class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header = field(default_factory=Header)
    height: uint32 = 0
    width: uint32 = 0
    encoding: str = ""
    is_bigendian: uint8 = 0
    step: uint32 = 0
    data: sequence[uint8] = field(default_factory=bytes)


@dataclass
class RegionOfInterest(IdlStruct, typename="sensor_msgs::msg::dds_::RegionOfInterest_"):
    x_offset: uint32 = 0
    y_offset: uint32 = 0
    height: uint32 = 0
    width: uint32 = 0
    do_rectify: bool = False


@dataclass
class CameraInfo(IdlStruct, typename="sensor_msgs::msg::dds_::CameraInfo_"):
    header: Header = field(default_factory=Header)
    height: uint32 = 0
    width: uint32 = 0
    distortion_model: str = "plumb_bob"
    d: sequence[float64] = field(default_factory=list)
    k: array[float64, 9] = field(default_factory=lambda: [0.0] * 9)
    r: array[float64, 9] = field(default_factory=lambda: [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0])
    p: array[float64, 12] = field(default_factory=lambda: [0.0] * 12)
    binning_x: uint32 = 0
    binning_y: uint32 = 0
    roi: RegionOfInterest = field(default_factory=RegionOfInterest)


@dataclass
class KeyValue(IdlStruct, typename="diagnostic_msgs::msg::dds_::KeyValue_"):
    key: str = ""
    value: str = ""


@dataclass
class DiagnosticStatus(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticStatus_"):
    level: uint8 = 0
    name: str = ""
    message: str = ""
    hardware_id: str = ""
    values: sequence[KeyValue] = field(default_factory=list)


@dataclass
class DiagnosticArray(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticArray_"):
    header: Header = field(default_factory=Header)
    status: sequence[DiagnosticStatus] = field(default_factory=list)


def stamp(t=None):
    t = time.time() if t is None else t
    return Time(sec=int(t), nanosec=int((t - int(t)) * 1e9))


def info(w, h, frame):
    f = 0.9 * w
    return CameraInfo(header=Header(stamp=stamp(), frame_id=frame), width=w, height=h,
                      k=[f, 0, w / 2, 0, f, h / 2, 0, 0, 1], p=[f, 0, w / 2, 0, 0, f, h / 2, 0, 0, 0, 1, 0])


@dataclass
class PoseStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PoseStamped_"):
    header: Header = field(default_factory=Header)
    pose: Pose = field(default_factory=Pose)


def bad_messages(writers, wrap_pose):
    """One message of each bad kind, on the driver-style topics; their names. `wrap_pose`
    makes the pose topic's message type of a header and a pose."""
    h = Header(stamp=stamp(), frame_id="x")
    inc = 2 * math.pi / 360
    writers["camera/depth/image_rect_raw"].write(
        Image(header=h, width=4, height=4, encoding="rgb8", step=12, data=bytes(48)))
    writers["camera/depth/image_rect_raw"].write(
        Image(header=h, width=64, height=48, encoding="16UC1", step=128, data=bytes(100)))
    writers["down/depth/image_rect_raw"].write(
        Image(header=h, width=100000, height=100000, encoding="16UC1", step=200000, data=bytes(16)))
    writers["pose"].write(wrap_pose(h, Pose(position=Vector3(float("nan"), 0, 0))))
    writers["scan"].write(LaserScan(header=h, angle_increment=inc, range_min=0.1, range_max=10.0, ranges=[]))
    writers["imu"].write(Imu(header=Header(stamp=stamp(time.time() - 30.0)), linear_acceleration=Vector3(0, 0, 9.81)))
    return ["encoding", "size", "too large", "nan pose", "no beams", "old stamp"]


def relay(dp, prefix, seconds, qos, bad_at):
    import signal
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    names = [("imu", Imu), ("scan", LaserScan), ("camera/depth/camera_info", CameraInfo),
             ("camera/depth/image_rect_raw", Image), ("down/depth/camera_info", CameraInfo),
             ("down/depth/image_rect_raw", Image), ("pose", PoseStamped)]
    legs = []
    for name, t in names:
        r = DataReader(dp, Topic(dp, "rt/" + prefix.strip("/") + "/" + name, t), qos=qos)
        w = DataWriter(dp, Topic(dp, "rt/" + name, t), qos=qos)
        legs.append((name, r, w))
    counts = {name: 0 for name, _, _ in legs}
    writers = {name: w for name, _, w in legs}
    bad_sent = []
    t0 = time.time()
    t_end = t0 + seconds
    while not stop and time.time() < t_end:
        if bad_at is not None and not bad_sent and time.time() > t0 + bad_at:
            bad_sent = bad_messages(writers, lambda h, p: PoseStamped(header=h, pose=p))
        idle = True
        for name, r, w in legs:
            for m in r.take(N=64):
                w.write(m)
                counts[name] += 1
                idle = False
        if idle:
            time.sleep(0.0005)
    print(json.dumps({"relayed": counts, "bad_sent": bad_sent}))
    return 0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--domain", type=int, required=True)
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--rate", type=float, default=30.0)
    ap.add_argument("--bad", action="store_true")
    ap.add_argument("--relay", metavar="PREFIX")
    ap.add_argument("--bad-at", type=float, metavar="S",
                    help="with --relay: one message of each bad kind S seconds in")
    args = ap.parse_args()
    dp = DomainParticipant(args.domain)
    # As rmw_cyclonedds writes: XCDR1, best effort for sensor data (SensorDataQoS).
    sensor = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(5),
                 Policy.DataRepresentation(use_cdrv0_representation=True))
    reliable = Qos(Policy.Reliability.Reliable(0), Policy.History.KeepLast(10),
                   Policy.DataRepresentation(use_cdrv0_representation=True))
    if args.relay:
        return relay(dp, args.relay, args.seconds, sensor, args.bad_at)

    def writer(name, t, q=sensor):
        return DataWriter(dp, Topic(dp, "rt/" + name.lstrip("/"), t), qos=q)

    def reader(name, t):
        return DataReader(dp, Topic(dp, "rt/" + name.lstrip("/"), t), qos=reliable)

    w_imu = writer("/imu", Imu)
    w_scan = writer("/scan", LaserScan)
    w_fwd = writer("/camera/depth/image_rect_raw", Image)
    w_fwd_info = writer("/camera/depth/camera_info", CameraInfo)
    w_down = writer("/down/depth/image_rect_raw", Image)
    w_down_info = writer("/down/depth/camera_info", CameraInfo)
    w_pose = writer("/pose", PoseWithCovarianceStamped)
    r_odom = reader("/sar/odometry", Odometry)
    r_sp = reader("/sar/setpoint", TwistStamped)
    r_diag = reader("/diagnostics", DiagnosticArray)

    # 848 x 480 millimetres at 3 m, one pixel at 0.6 m; 64 x 48 float metres at 1.25 m.
    fw, fh = 848, 480
    fwd_px = bytearray((3000).to_bytes(2, "little") * (fw * fh))
    at = (200 * fw + 400) * 2
    fwd_px[at:at + 2] = (600).to_bytes(2, "little")
    import struct
    down_px = struct.pack("<%df" % (64 * 48), *([1.25] * (64 * 48)))
    n_beams = 720
    inc = 2 * math.pi / n_beams
    ranges = [5.0] * n_beams
    ranges[540] = 1.0  # ROS +90 degrees: the left
    ranges[10] = float("inf")
    ranges[11] = float("nan")
    sent = {k: 0 for k in ["imu", "scan", "depth_forward", "depth_down", "slam_pose"]}
    bad_sent = []
    got = {"odometry": 0, "setpoint": 0, "diagnostics": 0}
    first = {}
    t_end = time.time() + args.seconds
    half = time.time() + args.seconds / 2
    period = 1.0 / args.rate
    while time.time() < t_end:
        h = Header(stamp=stamp(), frame_id="base_link")
        w_imu.write(Imu(header=h, linear_acceleration=Vector3(0.1, 0.2, 9.81),
                        angular_velocity=Vector3(0.0, 0.0, 0.3)))
        sent["imu"] += 1
        w_scan.write(LaserScan(header=h, angle_min=-math.pi, angle_max=math.pi - inc, angle_increment=inc,
                               range_min=0.15, range_max=12.0, ranges=ranges))
        sent["scan"] += 1
        w_fwd_info.write(info(fw, fh, "camera_depth_optical_frame"))
        w_fwd.write(Image(header=h, width=fw, height=fh, encoding="16UC1", step=fw * 2, data=bytes(fwd_px)))
        sent["depth_forward"] += 1
        w_down_info.write(info(64, 48, "down_depth_optical_frame"))
        w_down.write(Image(header=h, width=64, height=48, encoding="32FC1", step=256, data=down_px))
        sent["depth_down"] += 1
        cov = [0.0] * 36
        cov[0] = cov[7] = cov[14] = 0.01
        w_pose.write(PoseWithCovarianceStamped(header=Header(stamp=h.stamp, frame_id="map"), pose=PoseWithCovariance(
            pose=Pose(position=Vector3(1.0, 2.0, 1.5), orientation=Quaternion(0, 0, 0, 1)), covariance=cov)))
        sent["slam_pose"] += 1
        if args.bad and not bad_sent and time.time() > half:
            bad_sent = bad_messages({
                "camera/depth/image_rect_raw": w_fwd, "down/depth/image_rect_raw": w_down,
                "pose": w_pose, "scan": w_scan, "imu": w_imu},
                lambda h, p: PoseWithCovarianceStamped(header=h, pose=PoseWithCovariance(pose=p)))
        for name, r in [("odometry", r_odom), ("setpoint", r_sp), ("diagnostics", r_diag)]:
            for s in r.take(N=50):
                got[name] += 1
                if name not in first:
                    if name == "odometry":
                        p = s.pose.pose.position
                        first[name] = {"position": [p.x, p.y, p.z], "frame_id": s.header.frame_id,
                                       "child_frame_id": s.child_frame_id}
                    elif name == "setpoint":
                        v = s.twist.linear
                        first[name] = {"linear": [v.x, v.y, v.z]}
                    else:
                        st = s.status[0] if s.status else None
                        first[name] = {"name": st.name if st else None,
                                       "values": {kv.key: kv.value for kv in st.values} if st else {}}
        time.sleep(period)
    print(json.dumps({"sent": sent, "bad_sent": bad_sent, "got": got, "first": first}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
