#!/usr/bin/env python3
"""How far one flight's track lies from another's: for every estimated position of flight A
(the `/estimate` channel of its MCAP log, while airborne), the distance to the nearest point
of flight B's track; prints the median, 95th percentile and maximum, metres (horizontal).

    scripts/track_deviation.py A.mcap B.mcap

Needs the `mcap` package (as the tests do).
"""

import json
import math
import sys

# --help before the imports a fresh machine may not have yet: the header reads without them.
if sys.argv[1:2] in (["-h"], ["--help"]):
    print(__doc__)
    sys.exit(0)

from mcap.reader import make_reader


def track(path):
    pts = []
    with open(path, "rb") as f:
        for _, _, msg in make_reader(f).iter_messages(topics=["/estimate"]):
            d = json.loads(msg.data)
            p = d["pos_ned_m"]
            if -p[2] > 0.5:  # airborne
                pts.append((p[0], p[1]))
    return pts


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    a, b = track(sys.argv[1]), track(sys.argv[2])
    if not a or not b:
        sys.exit("no airborne estimate in one of the logs")
    d = sorted(min(math.hypot(x - u, y - v) for u, v in b) for x, y in a)
    q = lambda f: d[min(len(d) - 1, int(f * len(d)))]
    print(f"track deviation over {len(d)} points: median {q(0.5):.2f} m, p95 {q(0.95):.2f} m, max {d[-1]:.2f} m")


if __name__ == "__main__":
    main()
