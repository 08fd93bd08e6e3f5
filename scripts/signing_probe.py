#!/usr/bin/env python3
"""What an autopilot does with MAVLink 2 signing, seen from an independent client (pymavlink).

Sends SETUP_SIGNING with KEY to the autopilot, then asks for AUTOPILOT_VERSION three ways:
unsigned, signed with KEY, and signed with another key; then replays the KEY-signed frame.
Prints one line per probe, "answered" or "ignored", and a JSON summary. Run it against PX4 SIH
(scripts/px4_sih.sh start) and against the stand-in (`sar sitl`, with and without
--signing-key) to compare them; docs/reliability.md has the results.

Usage: scripts/signing_probe.py [--instance N] [--key HEX64]
"""

import argparse
import json
import os
import sys
import time

# --help before the imports a fresh machine may not have yet: the header reads without them.
if sys.argv[1:2] in (["-h"], ["--help"]):
    print(__doc__)
    sys.exit(0)

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

AUTOPILOT_VERSION = 148


def signing_time():
    """MAVLink signing time: 10 us units since 2015-01-01."""
    return int((time.time() - 1420070400) * 100000)


def frame(key, link_id, target, counter):
    """A COMMAND_LONG REQUEST_MESSAGE(AUTOPILOT_VERSION) frame, signed with `key` (None:
    unsigned)."""

    class Sink:
        def write(self, b):
            pass

    m = mav.MAVLink(Sink(), srcSystem=200, srcComponent=190)
    if key is not None:
        m.signing.secret_key = key
        m.signing.link_id = link_id
        m.signing.timestamp = signing_time()
        m.signing.sign_outgoing = True
    msg = mav.MAVLink_command_long_message(target, 1, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE,
                                           counter, AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
    return msg.pack(m)


def answered(conn, datagram, wait_s=1.5):
    """Sends `datagram` and says whether an AUTOPILOT_VERSION or a COMMAND_ACK came back."""
    # Answers to the previous probe (an ACK and the message) must not count for this one.
    quiet = time.monotonic() + 0.5
    while time.monotonic() < quiet:
        conn.recv_match(blocking=True, timeout=0.05)
    conn.write(datagram)
    end = time.monotonic() + wait_s
    while time.monotonic() < end:
        m = conn.recv_match(type=["AUTOPILOT_VERSION", "COMMAND_ACK"], blocking=True,
                            timeout=end - time.monotonic())
        if m is not None and (m.get_type() == "AUTOPILOT_VERSION"
                              or m.command == mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE):
            return True
    return False


def main():
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--instance", type=int, default=0)
    ap.add_argument("--key", default="")
    args = ap.parse_args()
    key = bytes.fromhex(args.key) if args.key else os.urandom(32)
    other = bytes(b ^ 0xFF for b in key)
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{14550 + args.instance}",
                                      source_system=200, source_component=190)
    # Frames from the autopilot may come signed; read them without checking.
    conn.mav.signing.allow_unsigned_callback = lambda *_: True
    hb = conn.wait_heartbeat(timeout=15)
    if hb is None:
        print("no heartbeat")
        return 1
    target = conn.target_system
    # The standard provisioning message (the autopilot is asked to use this key from now on).
    conn.mav.setup_signing_send(target, 1, list(key), signing_time())
    time.sleep(0.5)
    results = {}
    signed = frame(key, 1, target, 2)
    for name, dgram in [("unsigned", frame(None, 0, target, 1)),
                        ("signed with the key", signed),
                        ("signed with another key", frame(other, 1, target, 3)),
                        ("replay of the signed frame", signed)]:
        results[name] = "answered" if answered(conn, dgram) else "ignored"
        print(f"{name}: {results[name]}")
    print(json.dumps({"system": target, "autopilot": hb.autopilot, **results}))
    print("OK")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
