#!/usr/bin/env python3
"""An impaired network link for the two-host bench: a TCP proxy in user space.

This kernel has no `netem` qdisc, so the bench's impaired link is this proxy between the
relays: it accepts on `--listen` and forwards to `--to`, both directions, and holds each
chunk it reads for `--delay-ms` plus a uniform jitter of up to `--jitter-ms`. TCP keeps
order, so a chunk never overtakes the one before it (jitter becomes bunching, as on a real
link under TCP). A lost segment on a real link costs TCP a retransmission: with probability
`--loss` a chunk is held a further `--rto-ms` (Linux's minimum retransmission timeout,
200 ms), and what follows waits behind it (head-of-line blocking). Runs until SIGTERM or
SIGINT, then prints one JSON line: chunks and bytes each way, chunks "lost".
"""

import argparse
import asyncio
import json
import random
import signal
import time


async def pump(reader, writer, args, rng, counts, key):
    """Copies one direction, each chunk held until its release time, in order."""
    queue = asyncio.Queue()
    last = 0.0

    async def release():
        while True:
            at, data = await queue.get()
            if data is None:
                break
            wait = at - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
            writer.write(data)
            await writer.drain()
        writer.close()

    task = asyncio.create_task(release())
    try:
        while True:
            data = await reader.read(65536)
            if not data:
                break
            hold = (args.delay_ms + rng.uniform(0.0, args.jitter_ms)) / 1000.0
            if rng.random() < args.loss:
                hold += args.rto_ms / 1000.0
                counts[key + "_lost"] += 1
            at = max(last, time.monotonic() + hold)
            last = at
            counts[key + "_chunks"] += 1
            counts[key + "_bytes"] += len(data)
            await queue.put((at, data))
    except (ConnectionError, asyncio.CancelledError):
        pass
    await queue.put((0.0, None))
    await task


async def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--listen", required=True, help="HOST:PORT to accept on")
    ap.add_argument("--to", required=True, help="HOST:PORT to forward to")
    ap.add_argument("--delay-ms", type=float, default=5.0)
    ap.add_argument("--jitter-ms", type=float, default=20.0)
    ap.add_argument("--loss", type=float, default=0.01)
    ap.add_argument("--rto-ms", type=float, default=200.0)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    rng = random.Random(args.seed)
    counts = {k: 0 for k in ["up_chunks", "up_bytes", "up_lost", "down_chunks", "down_bytes", "down_lost", "connections"]}
    lhost, lport = args.listen.rsplit(":", 1)
    thost, tport = args.to.rsplit(":", 1)

    async def on_client(creader, cwriter):
        counts["connections"] += 1
        try:
            sreader, swriter = await asyncio.open_connection(thost, int(tport))
        except OSError:
            cwriter.close()
            return
        await asyncio.gather(
            pump(creader, swriter, args, rng, counts, "up"),
            pump(sreader, cwriter, args, rng, counts, "down"),
        )

    server = await asyncio.start_server(on_client, lhost, int(lport))
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    async with server:
        await stop.wait()
    print(json.dumps(counts), flush=True)


if __name__ == "__main__":
    asyncio.run(main())
