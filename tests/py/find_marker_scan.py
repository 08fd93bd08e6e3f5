#!/usr/bin/env python3
"""Exits 0 if the flight log holds a /scan message whose ranges are all 7.25 m (the marker
scans published by publish_scan.py), read with the Python `mcap` package."""

import json
import sys

from mcap.reader import make_reader

with open(sys.argv[1], "rb") as f:
    found = 0
    for _schema, channel, message in make_reader(f).iter_messages(topics=["/scan"]):
        ranges = json.loads(message.data)["ranges"]
        if len(ranges) == 72 and all(abs(r - 7.25) < 1e-4 for r in ranges):
            found += 1
print(f"marker scans in the log: {found}")
sys.exit(0 if found > 0 else 1)
