#!/usr/bin/env python3
"""Cost of one loopback UDP sendto, back to back and after the thread slept 5 ms.

On a VM whose vCPUs halt when idle, the first system calls after a sleep run slowly; this
probe shows it without any of the project's code (docs/benchmarks.md, issue 13).
"""
import socket
import sys
import time


def pct(v, p):
    v = sorted(v)
    return v[min(len(v) - 1, int(len(v) * p))] / 1000.0


def main():
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    a.bind(("127.0.0.1", 0))
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b.bind(("127.0.0.1", 0))
    b.setblocking(False)
    addr = b.getsockname()
    msg = b"x" * 60

    def drain():
        try:
            while True:
                b.recv(100)
        except BlockingIOError:
            pass

    for label, sleep_s in (("back to back", 0.0), ("after a 5 ms sleep", 0.005)):
        ts = []
        for _ in range(2000 if sleep_s == 0 else 400):
            if sleep_s:
                time.sleep(sleep_s)
            t = time.perf_counter_ns()
            a.sendto(msg, addr)
            ts.append(time.perf_counter_ns() - t)
            drain()
        print(f"sendto {label}: median {pct(ts, 0.5):.1f} us, p99 {pct(ts, 0.99):.1f} us")


if __name__ == "__main__":
    if sys.argv[1:2] in (["-h"], ["--help"]):
        print(__doc__)
        sys.exit(0)
    main()
