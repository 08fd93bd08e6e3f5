"""The ground truth of PX4 SIH's display link (HIL_STATE_QUATERNION on udpin 19410+i), which
the stand-in sends too: position relative to the first fix, for the conformance scripts'
checks that PX4's own estimate cannot hold (docs/px4.md, "The PX4 cases, run again and
again")."""

import math
import os

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

R_EARTH_M = 6378137.0


class Truth:
    """The latest ground-truth fix of one vehicle's display link."""

    def __init__(self, instance):
        self.m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{19410 + instance}",
                                            source_system=255, source_component=191)
        self.origin = None
        self.last = None

    def pump(self):
        """Reads every fix waiting, without blocking."""
        while True:
            msg = self.m.recv_match(type="HIL_STATE_QUATERNION", blocking=False)
            if msg is None:
                return
            if self.origin is None:
                self.origin = msg
            self.last = msg

    def ned(self):
        """North, east, down of the last fix from the first, metres (None before any)."""
        self.pump()
        if self.last is None:
            return None
        o, m = self.origin, self.last
        k = math.radians(1e-7) * R_EARTH_M
        return ((m.lat - o.lat) * k, (m.lon - o.lon) * k * math.cos(math.radians(o.lat * 1e-7)),
                -(m.alt - o.alt) * 1e-3)

    def up_m(self):
        """Height above the first fix, metres (NaN before any)."""
        p = self.ned()
        return math.nan if p is None else -p[2]
