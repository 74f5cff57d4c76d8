"""A bounded flood of hostile records on a fleet's estop and cmd keys (tests only, loopback).

    python tests/tools/flood.py ENDPOINT FLEET IDS RATE DURATION

Connects to ENDPOINT (tcp/127.0.0.1:PORT), then for DURATION seconds puts about RATE records/s,
round-robin on `<ns>/estop` and every agent's `<ns>/agent/<id>/out`: random bytes, well-framed
records with a wrong size, bad flags or a non-finite stamp, and valid Outputs carrying Commands
with random speeds (what a
confused or hostile agent would send). No valid Estop is in the flood: without security anyone
may engage or clear one (an engaged one is honoured from anyone, which is the safe side); with
security only the operator role may publish on the estop key (docs/security.md). On exit
(duration over or SIGTERM) prints `sent N in T s`.
"""

from __future__ import annotations

import json
import os
import random
import signal
import struct
import sys
import time

import zenoh
from fiedler.agent.net import wire


def main() -> None:
    endpoint, fleet, ids_arg, rate_arg, duration_arg = sys.argv[1:6]
    ids = [int(i) for i in ids_arg.split(",")]
    rate, duration = float(rate_arg), float(duration_arg)
    keys = wire.KeySpace(fleet)
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(c)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    rng = random.Random(10)
    pubs = [session.declare_publisher(keys.estop)] + [
        session.declare_publisher(keys.out(i)) for i in ids]
    head = wire.HEADER.pack(wire.MAGIC, wire.VERSION, int(wire.MsgType.ESTOP))

    def record(k: int, n: int) -> bytes:
        kind = n % 4
        if kind == 0:
            return os.urandom(rng.randrange(0, 64))
        if kind == 1:  # well framed, bad flags or wrong size
            return head + (bytes([rng.randrange(2, 256)]) + struct.pack("<d", time.time())
                           if n % 8 == 1 else os.urandom(rng.randrange(0, 24)))
        if k == 0:  # the estop's exact size: a bad flag byte, or a non-finite stamp
            return head + (struct.pack("<Bd", rng.randrange(2, 256), time.time()) if n % 2
                           else struct.pack("<Bd", 0, float("nan")))
        rid = ids[k - 1]
        return wire.encode_output(wire.encode(wire.Command(
            rid, n, rng.randrange(0, 1 << 40), time.time(), time.time(), rng.uniform(-0.5, 0.5),
            rng.uniform(-2.0, 2.0))))

    batch = 200
    pool = [[record(k, n) for n in range(64)] for k in range(len(pubs))]
    t0 = time.monotonic()
    sent = 0
    while not stop and time.monotonic() - t0 < duration:
        for j in range(batch):
            k = (sent + j) % len(pubs)
            pubs[k].put(pool[k][(sent + j) // len(pubs) % 64])
        sent += batch
        ahead = sent / rate - (time.monotonic() - t0)
        if ahead > 0:
            time.sleep(ahead)
    elapsed = time.monotonic() - t0
    print(f"sent {sent} in {elapsed:.2f} s", flush=True)
    session.close()


if __name__ == "__main__":
    main()
