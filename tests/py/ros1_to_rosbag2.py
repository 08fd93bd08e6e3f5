#!/usr/bin/env python3
"""Cuts a slice of a ROS 1 bag of real sensors into a rosbag2 recording (MCAP storage, CDR),
as a ROS 2 driver would have recorded it, for `ros2-bridge --play` (tests/data/ros2/).

Usage: ros1_to_rosbag2.py IN.bag OUT.mcap [--start S] [--seconds S] --topic SRC=DST ...

Read, and serialised as CDR, by the `rosbags` library (pip install rosbags); written by the
`mcap` library in rosbag2's layout (schema `ros2msg`, messages `cdr`; zstd chunks). What it
changes, and only this: each topic SRC is renamed DST; ROS 1's header `seq` goes (ROS 2 has
none); a `sensor_msgs/MultiEchoLaserScan` becomes a `sensor_msgs/LaserScan` of each beam's
first echo and intensity (what a scanner driver publishes in its single-echo mode: urg_node's
`/scan` against its `/echoes`). Stamps, frames and values are kept as recorded.
"""

import argparse
import sys
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore


def to_ros2(m, ts):
    """The same message as an instance of the ROS 2 type of that name, field by field; fields
    ROS 2 does not have (the header's seq) are left out."""
    if not hasattr(m, "__msgtype__"):
        if isinstance(m, list):
            return [to_ros2(x, ts) for x in m]
        return m
    cls = ts.types[m.__msgtype__]
    return cls(**{k: to_ros2(getattr(m, k), ts) for k in cls.__dataclass_fields__
                  if k != "__msgtype__"})


def first_echo(m, ts):
    """A LaserScan of each beam's first echo (+inf where a beam has none: REP 117's no return)."""
    scan = ts.types["sensor_msgs/msg/LaserScan"]

    def first(e):
        return e.echoes[0] if len(e.echoes) else float("inf")

    return scan(
        header=to_ros2(m.header, ts),
        angle_min=m.angle_min, angle_max=m.angle_max, angle_increment=m.angle_increment,
        time_increment=m.time_increment, scan_time=m.scan_time, range_min=m.range_min,
        range_max=m.range_max,
        ranges=np.array([first(e) for e in m.ranges], dtype=np.float32),
        intensities=np.array([first(e) for e in m.intensities], dtype=np.float32))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bag", type=Path)
    ap.add_argument("out", type=Path, help="the .mcap file to write")
    ap.add_argument("--start", type=float, default=0.0, help="seconds into the bag")
    ap.add_argument("--seconds", type=float, default=1e9, help="length of the slice")
    ap.add_argument("--topic", action="append", required=True, metavar="SRC=DST")
    args = ap.parse_args()
    renames = dict(t.split("=", 1) for t in args.topic)
    ros2 = get_typestore(Stores.ROS2_HUMBLE)
    counts = {}
    with AnyReader([args.bag], default_typestore=get_typestore(Stores.ROS1_NOETIC)) as reader:
        t0 = reader.start_time + int(args.start * 1e9)
        t1 = t0 + int(args.seconds * 1e9)
        conns = [c for c in reader.connections if c.topic in renames]
        missing = set(renames) - {c.topic for c in conns}
        if missing:
            print(f"no such topic in {args.bag}: {sorted(missing)}", file=sys.stderr)
            return 2
        with open(args.out, "wb") as f:
            writer = Writer(f, compression=CompressionType.ZSTD)
            writer.start(profile="ros2", library="tests/py/ros1_to_rosbag2.py")
            out = {}
            for c in conns:
                msgtype = c.msgtype
                if msgtype == "sensor_msgs/msg/MultiEchoLaserScan":
                    msgtype = "sensor_msgs/msg/LaserScan"
                text, _ = ros2.generate_msgdef(msgtype, ros_version=2)
                schema = writer.register_schema(name=msgtype, encoding="ros2msg",
                                                data=text.encode())
                channel = writer.register_channel(topic=renames[c.topic], message_encoding="cdr",
                                                  schema_id=schema)
                out[c.id] = (channel, msgtype, msgtype != c.msgtype)
            for c, t, raw in reader.messages(connections=conns, start=t0, stop=t1):
                m = reader.deserialize(raw, c.msgtype)
                channel, msgtype, convert = out[c.id]
                m = first_echo(m, ros2) if convert else to_ros2(m, ros2)
                writer.add_message(channel_id=channel, log_time=t, publish_time=t,
                                   data=bytes(ros2.serialize_cdr(m, msgtype)))
                counts[renames[c.topic]] = counts.get(renames[c.topic], 0) + 1
            writer.finish()
    print(counts)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
