"""The λ2 estimators side by side: message size, per-tick cost against N, release times.

    .venv/bin/python bench/estimators.py [--reps 300]

Per-tick cost: one agent's estimator stage (AgentEstimator.step, i.e. merge of what arrived,
λ2 of the view or one Yang / power round and its audit; the peers' states are re-sent for
the agent's round every tick, so every tick completes one) plus the control tick, in thread
CPU time, for an agent with 5 neighbours in a fleet of N (every robot in the view, fresh,
with 2 mm of pose noise each frame: from 32 robots on link state tracks λ2, docs/decisions.md
§39). Message: the encoded AgentState record (agent.wire) with a full view. Release:
`simulate` of every shipped config, each kind; with --run also a real-time `fiedler run` of
each (from its MCAP).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from fiedler.agent.config import load_config, parse_config
from fiedler.agent.core.exchange import AgentEstimator
from fiedler.agent.core.rounds import ROUND_KINDS
from fiedler.agent.core.tick import agent_tick, initial_agent_state
from fiedler.agent.net import wire
from fiedler.agent.params import agent_params, stage_settings
from fiedler.agent.sim.scenarios import grid_case
from fiedler.agent.sim.simulator import simulate

ROOT = Path(__file__).resolve().parents[1]


def tick_cost(n: int, kind: str, reps: int, audit: bool = True) -> tuple[float, int]:
    """Median µs per tick of one agent (stage + tick) in an N-robot grid, and message bytes."""
    side = int(np.ceil(np.sqrt(n)))
    data = grid_case(side, side)
    data["robots"] = data["robots"][:n]
    data["estimator"]["kind"] = kind
    data["estimator"]["audit"] = audit
    cfg = parse_config(data)
    rid = cfg.robot_ids[min(n - 1, side + 1)]  # an inner robot: several neighbours
    params = agent_params(cfg, rid)
    state = initial_agent_state(params, cfg.seed)
    stage = AgentEstimator(params, cfg.robot_ids, stage_settings(cfg), state.est)
    xy = {r.id: (r.start.x, r.start.y) for r in cfg.robots}
    own = xy[rid]
    peers = [r for r in cfg.robot_ids if r != rid]
    # every peer's message once, so the view is full and the round has its inputs
    msgs = {}
    for p in peers:
        ps = AgentEstimator(agent_params(cfg, p), cfg.robot_ids,
                            stage_settings(cfg), state.est)
        for q, pos in xy.items():  # a full view
            ps.view.xy[0, ps.index[q]] = pos
            ps.view.stamp[0, ps.index[q]] = 0
        ps.step(0, xy[p], frozenset(), False)
        msgs[p] = ps.message(0, xy[p], 1.0, False)
    near = [p for p in peers if np.hypot(xy[p][0] - own[0], xy[p][1] - own[1]) < 2.3]
    samples = []
    rng = np.random.default_rng(0)
    base = np.array([xy[r] for r in cfg.robot_ids])
    for k in range(reps):
        mine = tuple(stage.est[0].tolist())  # the peers' states of our round (as ours, so
        for p in near:  # the iteration stays finite): every tick completes a round
            stage.receive(replace(msgs[p], frame=k, round=stage.round, round_est=mine,
                                  prev_est=mine), own)
        if stage.needs_view:  # a fresh view of a fleet in motion: 2 mm of noise each frame
            stage.view.stamp[0] = k
            stage.view.xy[0] = base + rng.normal(0.0, 0.002, base.shape)
        t0 = time.thread_time_ns()
        est = stage.step(k, own, frozenset(near), True)
        agent_tick(np.array([*own, 0.0]), np.array(near), np.array([xy[p] for p in near]),
                   np.zeros((len(near), 5)), params, state, estimate=est)
        samples.append((time.thread_time_ns() - t0) / 1e3)
    m = stage.message(0, own, 1.0, True)
    rec = wire.AgentState(rid, 1, 0, 0.0, 0.0, own[0], own[1], 0.0, (0.0,) * 5, 1.0, True,
                          m.round, m.round_xy, m.round_est, m.prev_xy, m.prev_est, m.view)
    return statistics.median(samples), len(wire.encode(rec))


def _yang_states(kind: str) -> dict:
    """Yang needs every tick's states (decisions §23): state_every 1 for it."""
    return {"state_every": 1} if kind in ROUND_KINDS else {}


def release_time(name: str, kind: str) -> float:
    cfg = load_config(ROOT / "configs" / f"{name}.yaml").with_overrides(
        estimator={"kind": kind}, **_yang_states(kind))
    res = simulate(cfg)
    return float(res.released.argmax(0).max() * cfg.dt) if res.released[-1].all() \
        else float("inf")


def run_release_time(name: str, kind: str) -> float:
    """Latest robot release [s] of a real-time `fiedler run` of a shipped config."""
    from fiedler.agent.log.reader import read_log

    with tempfile.TemporaryDirectory() as tmp:
        cfg_path = Path(tmp) / f"{name}.yaml"
        cfg = load_config(ROOT / "configs" / f"{name}.yaml").with_overrides(
            estimator={"kind": kind}, **_yang_states(kind))
        import yaml

        cfg_path.write_text(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))
        out = Path(tmp) / "run.mcap"
        subprocess.run([sys.executable, "-m", "fiedler.agent.cli", "run", str(cfg_path),
                        "--out", str(out), "--no-status", "--no-report",
                        "--duration", str(min(cfg.duration_s, 45.0))],
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=False)
        log = read_log(out)
        times = []
        for rid in cfg.robot_ids:
            est = log.robots[rid].estimator
            times.append(float(est.t[np.argmax(est.released)]) if est.released.any()
                         else float("inf"))
        return max(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=300)
    ap.add_argument("--run", action="store_true", help="also real-time fiedler run releases")
    args = ap.parse_args()
    print("| N | kind | tick + stage [µs] | message [B] |")
    print("|---|---|---|---|")
    for n in (6, 25, 100):
        for kind, audit in (("linkstate", True), ("yang", True), ("yang", False),
                            ("power", True), ("power", False)):
            us, size = tick_cost(n, kind, args.reps, audit)
            label = kind if kind == "linkstate" else f"{kind}, audit {'on' if audit else 'off'}"
            print(f"| {n} | {label} | {us:.0f} | {size} |", flush=True)
    print()
    kinds = ("linkstate", "yang", "power")
    head = "| config | " + " | ".join(f"{k} release [s]" for k in kinds) + " |"
    print(head + "".join(f" run {k} [s] |" for k in kinds if args.run))
    print("|---|" + "---|" * len(kinds) * (2 if args.run else 1))
    for name in ("formation", "dragged", "table_v1_exp1", "table_v1_exp3", "section3_logdet",
                 "remark2_disconnected"):
        row = f"| {name} | " + " | ".join(f"{release_time(name, k):.2f}" for k in kinds) + " |"
        if args.run:
            row += "".join(f" {run_release_time(name, k):.2f} |" for k in kinds)
        print(row, flush=True)


if __name__ == "__main__":
    main()
