"""Lockstep speed: the wall time and the CPU per frame of `fiedler run --clock lockstep`.

    .venv/bin/python bench/lockstep.py [CONFIG] [--seconds 5] [--repeat 3]

A lockstep run goes as fast as its processes let it: the mocap emits frame n + 1 only once
every robot has stepped frame n, so CPU per frame sets the speed when the fleet fills the
cores. This runs CONFIG (configs/dragged.yaml by default, six robots) cut to --seconds of
experiment with `--no-report`, and reports the command's wall time, the frames per second of
wall time, and per role the CPU (utime + stime from /proc/<pid>/stat, last read 0.1 s before
the child exits) per frame. The suite's lockstep tests, most of its fleet lane, run at this
speed (docs/decisions.md §52). Run it alone on the machine; point PYTHONPATH at another
checkout's package to compare two trees.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> list[int]:
    out: list[int] = []
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            out += [int(c) for c in Path(f"/proc/{pid}/task/{task}/children").read_text().split()]
    except OSError:
        pass
    return out


def _cpu(pid: int) -> tuple[str, float] | None:
    try:
        comm = Path(f"/proc/{pid}/comm").read_text().strip()
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return comm, (int(fields[11]) + int(fields[12])) * TICK_S


def one_run(config: Path, seconds: float) -> dict[str, float]:
    """One lockstep run: its wall time, frames/s and CPU per frame [ms] by role."""
    data = yaml.safe_load(config.read_text())
    data["duration_s"] = seconds
    frames = round(seconds * float(data.get("rate_hz", 100.0)))
    last: dict[int, tuple[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / config.name
        cfg.write_text(yaml.safe_dump(data, sort_keys=False))
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.monotonic()
        proc = subprocess.Popen([sys.executable, "-m", "fiedler.agent.cli", "run", str(cfg),
                                 "--clock", "lockstep", "--no-report", "--no-status",
                                 "--out", str(Path(tmp) / "run.mcap")],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp)
        while proc.poll() is None:
            for pid in _children(proc.pid):
                if (c := _cpu(pid)) is not None:
                    last[pid] = c
            time.sleep(0.1)
        wall = time.monotonic() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"the run exited {proc.returncode}")
    total = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    row = {"wall_s": wall, "frames_per_wall_s": frames / wall,
           "cpu_s_whole_command": total, "cpu_ms_per_frame_all": 1e3 * total / frames}
    by_role: dict[str, list[float]] = {}
    for comm, cpu in last.values():
        by_role.setdefault(comm.split("-")[0], []).append(cpu)
    for role, cpus in sorted(by_role.items()):
        row[f"cpu_ms_per_frame_{role}_each"] = 1e3 * statistics.mean(cpus) / frames
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config", nargs="?", type=Path, default=REPO / "configs" / "dragged.yaml")
    ap.add_argument("--seconds", type=float, default=5.0, help="experiment seconds per run")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    rows = [one_run(args.config, args.seconds) for _ in range(args.repeat)]
    print(f"{args.config.name}, {args.seconds:g} s in lockstep, {args.repeat} runs")
    for key in rows[0]:
        vals = [r.get(key, float("nan")) for r in rows]
        print(f"  {key:36s} median {statistics.median(vals):8.2f}   "
              + "  ".join(f"{v:.2f}" for v in vals))


if __name__ == "__main__":
    main()
