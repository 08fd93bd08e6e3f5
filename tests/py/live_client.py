#!/usr/bin/env python3
"""Watches a flight live over the Foxglove WebSocket protocol, as Foxglove's "Open
connection" does: connects (retrying until the flight serves), reads the channel
advertisements, subscribes to the topics asked for and decodes what arrives with the
protobuf descriptors the server advertised (`mcap-protobuf-support`).

Usage: live_client.py ws://127.0.0.1:PORT [--topics /scan /slam/pose] [--count N] [--timeout S]
Prints one JSON object (messages per topic, a decoded sample of each) and exits 0 when every
topic delivered at least N messages before the timeout; 1 otherwise.
"""

import argparse
import asyncio
import base64
import json
import struct
import sys
import time

import websockets
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory


async def watch(url, topics, count, deadline):
    ws = None
    while ws is None:
        try:
            ws = await websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None)
        except OSError:
            if time.monotonic() > deadline:
                return None, "never connected"
            await asyncio.sleep(0.2)
    counts, decoded, subs, first = {t: 0 for t in topics}, {}, {}, {}
    factory = DecoderFactory()
    async with ws:
        while time.monotonic() < deadline and min(counts.values()) < count:
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=1.0)
            except asyncio.TimeoutError:
                continue
            except websockets.ConnectionClosed:
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") != "advertise":
                    continue
                new = []
                for ch in msg["channels"]:
                    if ch["topic"] in topics and ch["topic"] not in subs.values():
                        sub_id = len(subs) + 1
                        schema = Schema(id=ch["id"] + 1, name=ch["schemaName"], encoding="protobuf",
                                        data=base64.b64decode(ch["schema"]))
                        subs[sub_id] = ch["topic"]
                        decoded[ch["topic"]] = factory.decoder_for(ch["encoding"], schema)
                        new.append({"id": sub_id, "channelId": ch["id"]})
                if new:
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
            elif frame and frame[0] == 0x01:  # message data
                sub_id, _log_time = struct.unpack_from("<IQ", frame, 1)
                topic = subs.get(sub_id)
                if topic is None:
                    continue
                counts[topic] += 1
                # Every message must decode with the advertised schema.
                decoded_msg = decoded[topic](frame[13:])
                if counts[topic] == 1:
                    first[topic] = summarise(decoded_msg)
    return counts, first


def summarise(msg):
    """A few fields of a decoded message, for the report."""
    out = {"type": msg.DESCRIPTOR.full_name}
    if hasattr(msg, "ranges"):
        out["ranges"] = len(msg.ranges)
    if hasattr(msg, "pose") and msg.HasField("pose"):
        p = msg.pose.position
        out["position"] = [p.x, p.y, p.z]
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("url")
    ap.add_argument("--topics", nargs="+", default=["/scan", "/slam/pose"])
    ap.add_argument("--count", type=int, default=20)
    ap.add_argument("--timeout", type=float, default=120.0)
    args = ap.parse_args()
    counts, first = asyncio.run(watch(args.url, args.topics, args.count,
                                      time.monotonic() + args.timeout))
    if counts is None:
        print(json.dumps({"error": first}))
        return 1
    print(json.dumps({"counts": counts, "first": first}))
    return 0 if min(counts.values()) >= args.count else 1


if __name__ == "__main__":
    sys.exit(main())
