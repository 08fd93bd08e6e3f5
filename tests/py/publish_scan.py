#!/usr/bin/env python3
"""A LiDAR driver in Python: publishes planar scans on the flight stack's iceoryx2 service.

Follows the byte layout in perception/LAYOUT.md with ctypes. Publishes valid "marker" scans
(every range 7.25 m) and, interleaved, malformed ones (a NaN range; an oversized count), for
`--seconds` at 20 Hz. Prints how many of each it sent.
"""

import argparse
import ctypes
import math
import time

import iceoryx2 as iox2

SCAN_MAX_SECTORS = 360


class SampleHeader(ctypes.Structure):
    _fields_ = [("stamp_ns", ctypes.c_uint64), ("seq", ctypes.c_uint64)]


class LidarScan(ctypes.Structure):
    _fields_ = [
        ("header", SampleHeader),
        ("angle_min_rad", ctypes.c_float),
        ("angle_increment_rad", ctypes.c_float),
        ("range_min_m", ctypes.c_float),
        ("range_max_m", ctypes.c_float),
        ("count", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("ranges_m", ctypes.c_float * SCAN_MAX_SECTORS),
    ]

    @staticmethod
    def type_name():
        return "sar::LidarScan"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--system-id", type=int, default=1)
    ap.add_argument("--seconds", type=float, default=4.0)
    args = ap.parse_args()
    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
    name = iox2.ServiceName.new(f"sar/v{args.system_id}/scan")
    service = node.service_builder(name).publish_subscribe(LidarScan).open_or_create()
    publisher = service.publisher_builder().create()
    # The stream's wake-up event (same name): signalled after each sample, as drivers should,
    # so a consumer sleeps until data is there instead of polling (perception/LAYOUT.md).
    event = node.service_builder(name).event().open_or_create()
    notifier = event.notifier_builder().create()
    good = bad = 0
    seq = 1_000_000
    end = time.monotonic() + args.seconds
    while time.monotonic() < end:
        scan = LidarScan()
        scan.header.stamp_ns = time.monotonic_ns()
        scan.header.seq = seq
        seq += 1
        scan.angle_min_rad = 0.0
        scan.angle_increment_rad = 2 * math.pi / 72
        scan.range_min_m = 0.1
        scan.range_max_m = 12.0
        scan.count = 72
        for i in range(72):
            scan.ranges_m[i] = 7.25
        if (good + bad) % 2 == 1:
            if bad % 2 == 0:
                scan.ranges_m[10] = float("nan")
            else:
                scan.count = 1000
            bad += 1
        else:
            good += 1
        sample = publisher.loan_uninit()
        sample = sample.write_payload(scan)
        sample.send()
        notifier.notify()
        time.sleep(0.05)
    print(f"good {good}")
    print(f"malformed {bad}")


if __name__ == "__main__":
    main()
