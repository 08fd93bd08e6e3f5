#!/usr/bin/env python3
"""Exits 0 if the flight log holds a /scan message whose ranges are all 7.25 m (the marker
scans published by publish_scan.py), read with the Python `mcap` package and `mcap-protobuf-support`."""

import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

with open(sys.argv[1], "rb") as f:
    found = 0
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    for _schema, _channel, _message, scan in reader.iter_decoded_messages(topics=["/scan"]):
        ranges = list(scan.ranges)
        if len(ranges) == 72 and all(abs(r - 7.25) < 1e-4 for r in ranges):
            found += 1
print(f"marker scans in the log: {found}")
sys.exit(0 if found > 0 else 1)
