"""Start-up: seconds from `fiedler run` to the first command a bridge could receive (issue 16).

    .venv/bin/python bench/start.py --robots 6 20 [--repeat 3]

For each size, bench/capacity.py's ring of N robots runs 4 s with `--no-report`; a Zenoh
session of this script, connected to the fleet, notes when the first agent output (`/out` or
`/cmd`) and the first mocap frame pass. The targets: 3 s for 6 robots, 8 s for 20.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import yaml
import zenoh
from fiedler.agent.net.transport import free_tcp_ports

sys.path.insert(0, str(Path(__file__).resolve().parent))
from capacity import ring

TARGET_S = {6: 3.0, 20: 8.0}


def first_command_s(n: int) -> tuple[float, float]:
    """(first command, first mocap frame), seconds after `fiedler run` was started."""
    (port,) = free_tcp_ports(1)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    first: dict[str, float] = {}
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        kind = ("cmd" if key.endswith(("/out", "/cmd"))
                else "mocap" if key.endswith("/mocap") else None)
        if kind:
            with lock:
                first.setdefault(kind, time.perf_counter())

    session = zenoh.open(conf)
    sub = session.declare_subscriber("**", on_sample)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            cfg = Path(tmp) / "ring.yaml"
            cfg.write_text(yaml.safe_dump(ring(n, 100.0, 4.0)))
            t0 = time.perf_counter()
            with open(Path(tmp) / "run.txt", "wb") as out:
                subprocess.run([sys.executable, "-m", "fiedler.agent.cli", "run", str(cfg),
                                "--no-status", "--no-report", "--out", str(Path(tmp) / "r.mcap"),
                                "--connect", f"tcp/127.0.0.1:{port}"],
                               stdout=out, stderr=subprocess.STDOUT, timeout=300)
    finally:
        sub.undeclare()
        session.close()
    nan = float("nan")
    return first.get("cmd", nan) - t0, first.get("mocap", nan) - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robots", type=int, nargs="+", default=[6, 20])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    print("| robots | first command [s] | first mocap frame [s] | target |")
    print("|---|---|---|---|")
    for n in args.robots:
        for _ in range(args.repeat):
            cmd_s, mocap_s = first_command_s(n)
            target = TARGET_S.get(n)
            verdict = "" if target is None else \
                f"≤ {target:g} s: {'met' if cmd_s <= target else 'MISSED'}"
            print(f"| {n} | {cmd_s:.1f} | {mocap_s:.1f} | {verdict} |", flush=True)


if __name__ == "__main__":
    main()
