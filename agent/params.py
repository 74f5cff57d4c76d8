"""The core's parameters from an experiment config: the one adapter between the two.

agent.core takes plain frozen dataclasses (TickParams, StageSettings, EstimatorGains) and
knows nothing of pydantic or YAML; this module reads an ExperimentConfig into them. Times
become ticks here (hold, window, timeout, age), and the estimator gains are checked against
the convergence conditions of docs/maths.md §1.2/§1.4 (EstimatorGainError) before any tick.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from fiedler.agent.config import EstimatorConfig, ExperimentConfig
from fiedler.agent.core.estimator import EstimatorGains, validate_gains

if TYPE_CHECKING:  # imported where they are built: they load numba (the tick's kernels), and
    # `check_gains` runs in `fiedler run` before its bridges, mocap and recorder are forked
    from fiedler.agent.core.exchange import StageSettings
    from fiedler.agent.core.tick import TickParams


def estimator_gains(est: EstimatorConfig) -> EstimatorGains:
    """The Yang et al. estimator's gains (k1, k2, k3, γ, K_P, K_I) of estimator config `est`."""
    return EstimatorGains(k1=est.k1, k2=est.k2, k3=est.k3, gamma=est.gamma, K_P=est.K_P,
                          K_I=est.K_I)


def check_gains(cfg: ExperimentConfig) -> EstimatorGains:
    """The estimator's gains, validated when the Yang estimator runs (estimator.kind yang;
    EstimatorGainError): what `tick_params` checks, without building anything."""
    est, n = cfg.estimator, len(cfg.robots)
    gains = estimator_gains(est)
    if est.kind == "yang":  # link state runs no iteration: its gains would bind nothing
        validate_gains(gains, dt=cfg.dt / est.substeps, lambda2_max=est.lambda2_max or float(n),
                       lambda_max=est.lambda_max or float(n))
    return gains


def tick_params(cfg: ExperimentConfig, robot_ids: list[int]) -> TickParams:
    """Parameters for a batch of robots; validates the Yang estimator's gains when it runs
    (estimator.kind yang; EstimatorGainError)."""
    from fiedler.agent.core.tick import TickParams

    c, est = cfg.control, cfg.estimator
    robots = [cfg.robot(i) for i in robot_ids]
    gains = check_gains(cfg)
    return TickParams(
        robot_ids=tuple(robot_ids),
        goals=np.array([r.goal if r.goal is not None else (0.0, 0.0) for r in robots], float),
        has_goal=np.array([r.goal is not None for r in robots]),
        pinned=np.array([r.pinned for r in robots]),
        mode=c.mode,
        k_c=c.k_c,
        k_f=c.k_f,
        k_a=c.k_a,
        K_theta=c.K_theta,
        k_p=c.k_p,
        alpha_bar=c.alpha_bar,
        alpha_bar_det=c.alpha_bar_det,
        alpha_lower=c.alpha_lower,
        rho1=c.rho1,
        rho2=c.rho2,
        R=c.R,
        r=c.r,
        lambda_floor=c.lambda_floor,
        local_graph=c.local_graph,
        weight_floor=c.weight_floor,
        v_max=cfg.limits.v_max,
        omega_max=cfg.limits.omega_max,
        gains=gains,
        substeps=est.substeps,
        consensus=est.consensus,
        consensus_rho1=est.consensus_rho1 if est.consensus_rho1 is not None else c.rho2 - 0.3,
        dt=cfg.dt,
        hold_ticks=int(round(cfg.hold_s * cfg.rate_hz)),
        window_ticks=(est.power_window_rounds if est.kind == "power"
                      else max(1, int(round(cfg.release.window_s * cfg.rate_hz)))),
        tolerance=cfg.release.tolerance,
        neighbor_tolerance=cfg.release.neighbor_tolerance,
        kind=est.kind,
        health_tolerance=est.health_tolerance,
        audit=est.audit,
        audit_tolerance=est.audit_tolerance,
    )


def agent_params(cfg: ExperimentConfig, robot_id: int) -> TickParams:
    """Parameters of one robot (B = 1), as the agent process uses them."""
    return tick_params(cfg, [robot_id])


def fleet_params(cfg: ExperimentConfig) -> TickParams:
    """Parameters of every robot in config order (B = N), as the simulator uses them."""
    return tick_params(cfg, cfg.robot_ids)


def stage_settings(cfg: ExperimentConfig) -> StageSettings:
    """Timing of the estimator stage in ticks (exchange.AgentEstimator)."""
    from fiedler.agent.core.exchange import StageSettings

    est, rate = cfg.estimator, cfg.rate_hz
    return StageSettings(
        max_age_frames=max(1, round(est.linkstate_max_age_s * rate)),
        timeout_ticks=max(1, round(est.round_timeout_s * rate)),
        margin=est.candidate_margin_m,
    )
