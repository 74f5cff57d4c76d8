"""A straightforward numpy loop of a link-state experiment: the yardstick of issue 19.

The experiment `fiedler simulate` runs (configs/formation.yaml by default), written as one
plain loop: at each 100 Hz frame every robot takes its own pose and the positions its peers
sent (every state_every-th frame, one frame late), computes λ2 of that view with
np.linalg.eigvalsh (link state, exact), the law IV.16 (connectivity IV.3/IV.8 with the leverage
of the Laplacian grounded at k, formation IV.14, avoidance IV.15) and the unicycle map
(IV.18–IV.20); the world then takes one Euler-exact unicycle step under the wheel limit. No
logging: the poses and λ2 are kept in memory. The parameters come from the config through
fiedler.agent.params; the arithmetic is this file's. It assumes what the shipped link-state
configs hold: every peer within reach (no relaying), no delay, loss, noise or hold. Plain
numpy over the robots, a Python loop over the frames.

    .venv/bin/python bench/numpy_loop.py [--config configs/formation.yaml] [--duration 60]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from fiedler.agent.config import ExperimentConfig, load_config
from fiedler.agent.params import fleet_params

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class LoopResult:
    pose: np.ndarray  # (T, N, 3) true poses
    lambda2: np.ndarray  # (T, N) each robot's λ2 of its view
    final_pose: np.ndarray  # (N, 3)
    seconds: float  # wall time of the loop


def bump(d: np.ndarray, rho1: float, rho2: float) -> np.ndarray:
    """ψ(d) (II.1): 1 up to ρ1, 0 from ρ2, smooth between."""
    with np.errstate(divide="ignore", over="ignore"):
        s = 1.0 / np.maximum(d - rho1, 1e-150) - 1.0 / np.maximum(rho2 - d, 1e-150)
        return 1.0 / (1.0 + np.exp(-s))


def log_slope(d: np.ndarray, rho1: float, rho2: float) -> np.ndarray:
    """ψ'/ψ (d) = −(1 − ψ)(1/a² + 1/b²), a = d − ρ1, b = ρ2 − d."""
    ia = 1.0 / np.maximum(d - rho1, 1e-150)
    ib = 1.0 / np.maximum(rho2 - d, 1e-150)
    with np.errstate(over="ignore"):
        return -(1.0 / (1.0 + np.exp(ia - ib))) * (ia * ia + ib * ib)


def view_lambda2(views: np.ndarray, rho1: float, rho2: float) -> np.ndarray:
    """λ2 of the bump-weighted Laplacian (II.2) of each view (B, n, 2), (B,)."""
    d = np.linalg.norm(views[:, :, None] - views[:, None], axis=-1)
    w = bump(d, rho1, rho2)
    w[:, np.arange(d.shape[1]), np.arange(d.shape[1])] = 0.0
    lap = -w
    lap[:, np.arange(d.shape[1]), np.arange(d.shape[1])] = w.sum(-1)
    return np.linalg.eigvalsh(lap)[:, 1]


def wrap(a: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(a), np.cos(a))


def control(x: np.ndarray, peers: np.ndarray, lam: np.ndarray, p) -> np.ndarray:
    """(v, ω) (N, 2) of the robots at poses x (N, 3), peers[k] (N − 1, 2) what robot k heard
    and lam (N,) the λ2 of its view: the law IV.16 and the unicycle map IV.18–IV.20."""
    rel = x[:, None, :2] - peers  # (N, N − 1, 2)
    d = np.linalg.norm(rel, axis=-1)
    # avoidance (IV.15): 4(R² − r²)(d² − R²)/(d² − r²)³ for d < R
    d2 = np.maximum(d * d, 1.0001 * p.r * p.r)
    a = (d * d < p.R**2) * 4.0 * (p.R**2 - p.r**2) * (d2 - p.R**2) / (d2 - p.r**2) ** 3
    tau_a = -p.k_a * np.einsum("kj,kjc->kc", a, rel)
    # connectivity (IV.3, IV.8): leverage of each k–j edge from the Laplacian grounded at k;
    # a non-neighbour stays in it as an isolated node tied to ground with weight 1.
    nb = d < p.rho2
    beta = np.minimum(1.0 - p.alpha_bar**2 / np.maximum(lam, p.lambda_floor) ** 2, 0.0)
    w_k = np.where(nb, np.maximum(bump(d, p.rho1, p.rho2), p.weight_floor), 1.0)
    w_nn = bump(np.linalg.norm(peers[:, :, None] - peers[:, None], axis=-1), p.rho1, p.rho2)
    w_nn *= nb[:, :, None] & nb[:, None, :]
    m = np.arange(peers.shape[1])
    w_nn[:, m, m] = 0.0
    grounded = -w_nn
    grounded[:, m, m] = w_k + w_nn.sum(-1)
    leverage = nb * w_k * np.diagonal(np.linalg.inv(grounded), axis1=1, axis2=2)
    coef = leverage * log_slope(d, p.rho1, p.rho2) / np.maximum(d, 1e-12)
    tau_c = -p.k_c * beta[:, None] * np.einsum("kj,kjc->kc", coef, rel)
    tau = tau_c + p.formation_gain * (x[:, :2] - p.goals) + tau_a
    norm = np.hypot(tau[:, 0], tau[:, 1])
    e = wrap(x[:, 2] - np.arctan2(tau[:, 1], tau[:, 0]))
    moving = norm > 1e-9
    v = moving * np.clip(p.k_p * np.cos(e) * norm, -p.v_max, p.v_max)
    return np.column_stack([v, moving * np.clip(-p.K_theta * e, -p.omega_max, p.omega_max)])


def unicycle_step(x: np.ndarray, cmd: np.ndarray, base: np.ndarray, wheel_max: float,
                  dt: float) -> np.ndarray:
    """One exact step of the unicycles (IV.17), their wheel speeds limited to wheel_max."""
    v, w = cmd[:, 0], cmd[:, 1]
    peak = np.maximum(np.abs(v + 0.5 * base * w), np.abs(v - 0.5 * base * w))
    scale = np.where(peak > wheel_max, wheel_max / np.maximum(peak, 1e-300), 1.0)
    v, w = v * scale, w * scale
    th, th1 = x[:, 2], x[:, 2] + w * dt
    straight = np.abs(w) < 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        rad = v / w
        dx = np.where(straight, v * dt * np.cos(th), rad * (np.sin(th1) - np.sin(th)))
        dy = np.where(straight, v * dt * np.sin(th), -rad * (np.cos(th1) - np.cos(th)))
    return np.column_stack([x[:, 0] + dx, x[:, 1] + dy, wrap(th1)])


def run(cfg: ExperimentConfig) -> LoopResult:
    """The experiment, frame by frame; numpy over the robots."""
    p = fleet_params(cfg)
    n, steps, dt = len(cfg.robots), cfg.n_ticks, cfg.dt
    x = np.array([[r.start.x, r.start.y, r.start.theta] for r in cfg.robots], dtype=float)
    base = np.array([cfg.robot(rid).wheel_base for rid in cfg.robot_ids])
    others = np.array([[j for j in range(n) if j != k] for k in range(n)])
    own = np.arange(n)
    sent = None  # what each robot last published (nothing before frame 0's messages)
    pose, lam2 = np.empty((steps, n, 3)), np.zeros((steps, n))
    t0 = time.perf_counter()
    for step in range(steps):
        pose[step] = x
        cmd = np.zeros((n, 2))
        if sent is not None:  # released once every robot is in view
            views = np.repeat(sent[None], n, axis=0)
            views[own, own] = x[:, :2]
            lam2[step] = view_lambda2(views, p.rho1, p.rho2)
            cmd = control(x, sent[others], lam2[step], p)
        if step % cfg.state_every == 0:
            sent = x[:, :2].copy()
        x = unicycle_step(x, cmd, base, cfg.limits.wheel_speed_max, dt)
    return LoopResult(pose, lam2, x, time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "formation.yaml")
    ap.add_argument("--duration", type=float, default=60.0)
    args = ap.parse_args()
    cfg = load_config(args.config).with_overrides(duration_s=args.duration)
    res = run(cfg)
    sim_s = cfg.n_ticks * cfg.dt
    print(f"{cfg.name}: {sim_s:g} s simulated by the numpy loop in {res.seconds:.2f} s "
          f"({sim_s / res.seconds:.0f}x real time)")


if __name__ == "__main__":
    main()
