#!/usr/bin/env python3
"""pymavlink's MAVLink 2 signing, as an independent peer for our signing code.

  signing_peer.py sign KEYHEX N     prints N signed HEARTBEATs (hex, one frame a line), then
                                    the first one again (a replay)
  signing_peer.py verify KEYHEX     reads frames (hex, one a line) from stdin and prints, for
                                    each, "ok" or "refused" as pymavlink's receiver sees it
"""
import sys
import time

from pymavlink.dialects.v20 import common as mav


def link(key, sign_outgoing):
    class Sink:
        def write(self, b):
            pass

    m = mav.MAVLink(Sink(), srcSystem=42, srcComponent=1)
    m.signing.secret_key = key
    m.signing.link_id = 7
    # Signing time: 10 us units since 2015-01-01 (pymavlink's own MAVLink object starts at 0,
    # which a receiver rightly refuses as a stream more than a minute old).
    m.signing.timestamp = int((time.time() - 1420070400) * 100000)
    m.signing.sign_outgoing = sign_outgoing
    m.signing.allow_unsigned_callback = None
    m.robust_parsing = True
    return m


def main():
    mode, key = sys.argv[1], bytes.fromhex(sys.argv[2])
    if mode == "sign":
        m = link(key, True)
        frames = []
        for _ in range(int(sys.argv[3])):
            hb = mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
            frames.append(hb.pack(m).hex())
        for f in frames + frames[:1]:
            print(f)
        return
    m = link(key, False)
    for line in sys.stdin:
        line = line.strip()
        if not line:
            continue
        before = m.signing.goodsig_count
        try:
            m.parse_buffer(bytes.fromhex(line))
        except mav.MAVError:
            pass
        print("ok" if m.signing.goodsig_count > before else "refused")
        sys.stdout.flush()


if __name__ == "__main__":
    main()
