#!/usr/bin/env python3
"""What one wake-up of a thread costs this machine in CPU: the unit a robot's frame is paid in.

A thread that sleeps until the next 10 ms tick and wakes is timed with `time.thread_time` over
--frames ticks, for a plain sleep and for a `threading.Condition` wait (how an agent waits for
its frame), with and without a Zenoh session open in the process. On a desktop a wake-up costs
a few µs; on this project's nested-virtualised 2-core machine it cost 44–110 µs (2026-12-24),
which is why `bench/cost.py` counts wake-ups per frame beside CPU (docs/decisions.md §46).

usage: .venv/bin/python bench/wakeup.py [--frames 500]
"""

from __future__ import annotations

import argparse
import threading
import time
from collections.abc import Callable


def cost_per_wakeup(wait: Callable[[float], object], frames: int) -> float:
    """Thread CPU [µs] per wake-up of a loop that waits for the next 10 ms tick."""
    t = time.monotonic()
    c0 = time.thread_time()
    for _ in range(frames):
        t += 0.01
        wait(max(0.0, t - time.monotonic()))
    return 1e6 * (time.thread_time() - c0) / frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=500)
    a = ap.parse_args()
    cond = threading.Condition()

    def cond_wait(timeout: float) -> None:
        with cond:
            cond.wait(timeout)

    rows = [("time.sleep", time.sleep), ("Condition.wait", cond_wait)]
    for name, fn in rows:
        print(f"{name:36s} {cost_per_wakeup(fn, a.frames):6.1f} µs of CPU per wake-up")
    import zenoh

    session = zenoh.open(zenoh.Config())
    try:
        for name, fn in rows:
            print(f"{name + ', Zenoh session open':36s} "
                  f"{cost_per_wakeup(fn, a.frames):6.1f} µs of CPU per wake-up")
    finally:
        session.close()


if __name__ == "__main__":
    main()
