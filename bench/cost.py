"""What a robot costs: CPU per 10 ms frame, memory and threads of every process of `fiedler run`.

Runs `fiedler run CONFIG` (real-time clock, loopback bridges, simulated mocap), waits until the
fleet moves, then reads /proc/<pid>/stat and /proc/<pid>/task/*/stat of every child over a
window: CPU [ms] per frame (1/rate_hz) per process, summed by role, and per thread name, so the
share of Zenoh's own threads (rx-*, tx-*, net-*, app-*, acc-*) against the Python thread shows.

    .venv/bin/python bench/cost.py configs/formation.yaml --window 10 --from 2 --floor
    .venv/bin/python bench/cost.py configs/formation.yaml --cpu-quota-us 1000 --period-us 20000

--cpu-quota-us puts every agent, once it runs, in its own cgroup v1 `cpu` group with that quota
per period (an onboard computer's budget, docs/runtime.md "What a robot costs").
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

from fiedler.agent.runtime.forking import child_role

ROOT = Path(__file__).resolve().parents[1]
CLK = os.sysconf("SC_CLK_TCK")
CGROUP = Path("/sys/fs/cgroup/cpu")
FORKED_NAMES = {"agent", "bridge", "vcreate", "mocap", "recorder", "emulator"}


def _stat(path: str) -> tuple[str, float] | None:
    """(comm, user+system CPU seconds) of a /proc stat file, None if it is gone."""
    try:
        text = Path(path).read_text()
    except OSError:
        return None
    comm = text[text.index("(") + 1:text.rindex(")")]
    f = text[text.rindex(")") + 2:].split()
    return comm, (int(f[11]) + int(f[12])) / CLK


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def _shares_mb(pid: int) -> tuple[float, float]:
    """(PSS, private) [MB] from /proc/<pid>/smaps_rollup. A forked child's RSS counts every
    page it still shares with `fiedler run` and its siblings (numba's code, the imports);
    PSS splits those among the sharers, and private is what the process alone adds."""
    got = {"Pss": math.nan, "Private_Clean": 0.0, "Private_Dirty": 0.0}
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            name, _, rest = line.partition(":")
            if name in got:
                got[name] = int(rest.split()[0]) / 1024
    except OSError:
        pass
    return got["Pss"], got["Private_Clean"] + got["Private_Dirty"]


def children(fleet: str) -> dict[int, str]:
    """pid → role name ("agent-3", "bridge-1", "mocap", "record") of the fleet's processes,
    exec'd (by command line) or forked from `fiedler run` (by /proc comm name)."""
    out: dict[int, str] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            argv = Path(f"/proc/{entry}/cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        if fleet not in argv:
            continue
        found = child_role(entry)
        if found is not None:
            role, rid = found
            out[int(entry)] = f"{role}-{rid}" if rid else role
    return out


def _blocks(path: str) -> int:
    """Voluntary context switches of a thread: each is one sleep, so one wake-up to come."""
    try:
        for line in Path(path).read_text().splitlines():
            if line.startswith("voluntary_ctxt_switches:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def snapshot(pids: dict[int, str]) -> dict[int, dict[str, float]]:
    """pid → {thread name: CPU seconds} (threads of one name summed), "_total", and
    "_wakes" (wake-ups of all its threads: on this machine each costs 44–110 µs of CPU,
    bench/wakeup.py; docs/decisions.md §46)."""
    snap: dict[int, dict[str, float]] = {}
    for pid in pids:
        threads: dict[str, float] = defaultdict(float)
        try:
            tids = os.listdir(f"/proc/{pid}/task")
        except OSError:
            continue
        for tid in tids:
            st = _stat(f"/proc/{pid}/task/{tid}/stat")
            if st is not None:
                name = st[0].rstrip("0123456789-")
                # a forked child's Python threads carry its name (agent-3), not "python"
                threads["python" if name in FORKED_NAMES else name] += st[1]
                threads["_wakes"] += _blocks(f"/proc/{pid}/task/{tid}/status")
        tot = _stat(f"/proc/{pid}/stat")
        if tot is not None:
            threads["_total"] = tot[1]
            threads["_threads"] = len(tids)
            snap[pid] = dict(threads)
    return snap


def limit_cpu(pid: int, quota_us: int, period_us: int) -> bool:
    """Put `pid` in its own cgroup v1 cpu group with quota/period; False where not writable."""
    g = CGROUP / f"fiedler-bench-{pid}"
    try:
        g.mkdir(exist_ok=True)
        (g / "cpu.cfs_period_us").write_text(str(period_us))
        (g / "cpu.cfs_quota_us").write_text(str(quota_us))
        (g / "cgroup.procs").write_text(str(pid))
        return True
    except OSError:
        return False


def release_cgroups() -> None:
    for g in CGROUP.glob("fiedler-bench-*"):
        with contextlib.suppress(OSError):
            g.rmdir()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config", nargs="?", default=str(ROOT / "configs" / "formation.yaml"))
    # the shipped formation moves from its first frames (no hold) and ends at 20 s: 2–12 s
    ap.add_argument("--from", dest="t_from", type=float, default=2.0,
                    help="seconds after the first command at which the window opens")
    ap.add_argument("--window", type=float, default=10.0)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--cpu-quota-us", type=int, default=0)
    ap.add_argument("--period-us", type=int, default=20000)
    ap.add_argument("--quota-after", type=float, default=4.0,
                    help="seconds after the agents appear at which the quota is set")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here too")
    ap.add_argument("--keep", type=Path, default=None,
                    help="write the run's MCAP and report into this folder and keep them")
    ap.add_argument("--floor", action="store_true",
                    help="then run bench/zenoh_floor.py with as many robots (all-to-all), so the "
                    "plain-zenoh floor of the same message pattern is measured in the same run")
    ap.add_argument("extra", nargs="*", help="more `fiedler run` options (after --)")
    a = ap.parse_args()
    import yaml

    rate = float(yaml.safe_load(Path(a.config).read_text()).get("rate_hz", 100.0))
    frame_s = 1.0 / rate
    fleet = f"cost{os.getpid()}"
    duration = a.duration if a.duration is not None else a.t_from + a.window + 5.0
    with tempfile.TemporaryDirectory() as tmp:
        out = (a.keep or Path(tmp)) / "cost.mcap"
        out.parent.mkdir(parents=True, exist_ok=True)
        argv = [sys.executable, "-m", "fiedler.agent.cli", "run", a.config, "--fleet", fleet,
                "--duration", str(duration), "--out", str(out), "--no-report", *a.extra]
        t_start = time.monotonic()
        run = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               start_new_session=True)
        try:
            pids: dict[int, str] = {}
            while time.monotonic() - t_start < 60 and len(
                    [r for r in pids.values() if r.startswith("agent")]) == 0:
                time.sleep(0.2)
                pids = children(fleet)
            time.sleep(1.0)
            pids = children(fleet)
            limited = 0
            if a.cpu_quota_us:
                # Once the agents have started (imports under a 5 % quota take many seconds,
                # and a board's agent starts before the experiment does).
                time.sleep(a.quota_after)
                limited = sum(limit_cpu(p, a.cpu_quota_us, a.period_us)
                              for p, r in pids.items() if r.startswith("agent"))
            time.sleep(max(0.0, a.t_from - 1.0 - (a.quota_after if a.cpu_quota_us else 0.0)))
            s0, t0 = snapshot(pids), time.monotonic()
            time.sleep(a.window)
            s1, t1 = snapshot(pids), time.monotonic()
            rss = {p: _rss_mb(p) for p in pids}
            shares = {p: _shares_mb(p) for p in pids}
            text, _ = run.communicate(timeout=duration + 120)
        finally:
            if run.poll() is None:
                os.killpg(run.pid, signal.SIGINT)
                run.wait(30)
            release_cgroups()
    frames = (t1 - t0) / frame_s
    by_role: dict[str, list[dict[str, float]]] = defaultdict(list)
    for pid, role in sorted(pids.items(), key=lambda kv: kv[1]):
        if pid not in s0 or pid not in s1:
            continue
        d = {k: 1e3 * (s1[pid].get(k, 0.0) - s0[pid].get(k, 0.0)) / frames
             for k in s1[pid] if not k.startswith("_threads")}
        d["_threads"] = s1[pid]["_threads"]
        d["_rss_mb"] = rss[pid]
        d["_pss_mb"], d["_private_mb"] = shares[pid]
        by_role[role.split("-")[0]].append(d)
    result: dict[str, dict[str, float]] = {}
    print(f"{Path(a.config).name}: CPU per {1e3 * frame_s:.0f} ms frame over {t1 - t0:.1f} s"
          + (f", {limited} agents held to {a.cpu_quota_us} µs per {a.period_us} µs"
             if a.cpu_quota_us else ""))
    for role, rows in by_role.items():
        tot = [r["_total"] for r in rows]
        threads = sorted({k for r in rows for k in r if not k.startswith("_")},
                         key=lambda k: -sum(r.get(k, 0.0) for r in rows))
        share = ", ".join(f"{k} {sum(r.get(k, 0.0) for r in rows) / len(rows):.3f}"
                          for k in threads[:6])
        # wake-ups are counted, not timed: _wakes is in thousandths per frame here (d's scale)
        wakes = sum(r.get("_wakes", 0.0) for r in rows) / len(rows) / 1e3
        result[role] = {"ms_per_frame_mean": sum(tot) / len(tot), "ms_per_frame_max": max(tot),
                        "wakeups_per_frame": wakes,
                        "rss_mb_max": max(r["_rss_mb"] for r in rows),
                        "pss_mb_max": max(r["_pss_mb"] for r in rows),
                        "private_mb_max": max(r["_private_mb"] for r in rows),
                        "threads": max(r["_threads"] for r in rows), "n": len(rows)}
        print(f"  {role:8s} ×{len(rows):2d}: {sum(tot) / len(tot):.3f} ms mean, {max(tot):.3f} max;"
              f" {wakes:.1f} wake-ups; RSS ≤ {result[role]['rss_mb_max']:.0f} MB"
              f" (PSS ≤ {result[role]['pss_mb_max']:.0f}, private ≤"
              f" {result[role]['private_mb_max']:.0f});"
              f" {int(result[role]['threads'])} threads;"
              f" by thread: {share}")
    total = sum(r["_total"] for rows in by_role.values() for r in rows) * frames / (t1 - t0) / 1e3
    print(f"  all processes: {total:.2f} cores")
    print("\n".join(text.splitlines()[-16:]))  # the run's own summary table and verdict
    if a.floor:
        n = sum(len(rows) for role, rows in by_role.items() if role == "agent")
        floor = subprocess.run(
            [sys.executable, str(ROOT / "bench" / "zenoh_floor.py"), "--robots", str(n),
             "--seconds", str(a.window)], capture_output=True, text=True, timeout=300)
        print("  floor (bench/zenoh_floor.py, plain zenoh-python):",
              floor.stdout.strip().splitlines()[-1] if floor.stdout.strip() else floor.stderr)
    if a.json:
        a.json.write_text(json.dumps({"config": a.config, "roles": result, "cores": total,
                                      "quota_us": a.cpu_quota_us, "period_us": a.period_us},
                                     indent=1))


if __name__ == "__main__":
    main()
