"""The onboard-budget run (issue 16): the README experiment with every agent held to an onboard
computer's CPU budget, against `simulate`.

    .venv/bin/python bench/onboard.py [configs/formation.yaml] [--quota-us 1000] [--period-us 20000]

Runs `bench/cost.py CONFIG --cpu-quota-us Q --period-us P --keep DIR` (a cgroup v1 `cpu` quota
put on each agent once it has started: imports under a small quota take many seconds), then
reads the run's MCAP and prints, per robot: its release time against `fiedler simulate`'s, and
the share of the frames after its release on which it sent a command. The targets: every robot
commands on ≥ 99 % of those frames and is released within 1.5× the simulator's time. Needs root
and a writable /sys/fs/cgroup/cpu (bench/cost.py says so otherwise).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from fiedler.agent.config import load_config
from fiedler.agent.log.reader import read_log
from fiedler.agent.sim.simulator import simulate

ROOT = Path(__file__).resolve().parents[1]


def released_at(t: np.ndarray, released: np.ndarray) -> float | None:
    idx = np.flatnonzero(np.asarray(released, dtype=bool))
    return float(t[idx[0]]) if len(idx) else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("config", nargs="?", default=str(ROOT / "configs" / "formation.yaml"))
    ap.add_argument("--quota-us", type=int, default=1000)
    ap.add_argument("--period-us", type=int, default=20000)
    args = ap.parse_args()
    cfg = load_config(args.config)
    sim = simulate(cfg)
    sim_release = {rid: released_at(sim.t, sim.released[:, k])
                   for k, rid in enumerate(sim.ids)}
    with tempfile.TemporaryDirectory(prefix="fiedler-onboard-") as tmp:
        keep = Path(tmp)
        r = subprocess.run([sys.executable, str(ROOT / "bench" / "cost.py"), args.config,
                            "--cpu-quota-us", str(args.quota_us), "--period-us",
                            str(args.period_us), "--duration", str(cfg.duration_s),
                            "--keep", str(keep)], cwd=ROOT, capture_output=True, text=True)
        lines = [ln for ln in r.stdout.splitlines() if "recorder" not in ln]
        print("\n".join(lines[:8]))
        if r.returncode != 0 or not (keep / "cost.mcap").is_file():
            sys.exit(f"bench/cost.py failed (rc {r.returncode}): {r.stderr.strip()[-400:]}")
        log = read_log(keep / "cost.mcap")
    print(f"each agent held to {args.quota_us} µs of CPU per {args.period_us} µs")
    worst_cmd, worst_ratio = 100.0, 0.0
    for rid in cfg.robot_ids:
        rl = log.robots[rid]
        t_rel = released_at(rl.estimator.t, rl.estimator.released)
        t_sim = sim_release.get(rid)
        if t_rel is None or t_sim is None:
            print(f"robot {rid}: never released (simulate: {t_sim})")
            worst_cmd, worst_ratio = 0.0, float("inf")
            continue
        frames = int(round((log.t_end - t_rel) * cfg.rate_hz))
        cmd_t = np.asarray(rl.command.t)
        got = len(np.unique(np.round(cmd_t[cmd_t >= t_rel] * cfg.rate_hz)))
        pct = 100.0 * got / max(frames, 1)
        ratio = t_rel / t_sim if t_sim > 0 else float("inf")
        worst_cmd, worst_ratio = min(worst_cmd, pct), max(worst_ratio, ratio)
        print(f"robot {rid}: released {t_rel:.2f} s (simulate {t_sim:.2f} s, ×{ratio:.2f}); "
              f"commanded on {got}/{frames} frames after release ({pct:.1f} %)")
    ok = worst_cmd >= 99.0 and worst_ratio <= 1.5
    print(f"worst: commands on {worst_cmd:.1f} % of frames after release (target ≥ 99 %), "
          f"release ×{worst_ratio:.2f} of simulate (target ≤ 1.5): "
          f"{'MET' if ok else 'MISSED'}")


if __name__ == "__main__":
    main()
