"""Scenario generators for tests and benchmarks: random formations and large fleets.

Plain config dictionaries (the YAML's shape), deterministic for a seed; `parse_config` turns
them into an ExperimentConfig.
"""

from __future__ import annotations

import numpy as np
from fiedler.agent.core.graph import lambda2_of_positions


def random_case(seed: int, feasible: bool) -> dict:
    """Six robots from a jittered 2×3 grid to a random hexagon (feasible: λ2(goals) ≥ 1.2,
    goals ≥ 0.8 m apart) or to goals 3–4 m out in every direction (infeasible)."""
    rng = np.random.default_rng(seed)
    grid = np.array([[x, y] for y in (0.4, -0.4) for x in (-0.8, 0.0, 0.8)])
    starts = grid + rng.uniform(-0.02, 0.02, grid.shape)  # ≥ 0.76 m apart
    if feasible:
        while True:
            radius = rng.uniform(0.85, 1.3)
            ang = rng.uniform(0, 2 * np.pi) + np.arange(6) * np.pi / 3
            goals = radius * np.column_stack([np.cos(ang), np.sin(ang)])
            goals += rng.uniform(-0.05, 0.05, goals.shape)
            d = np.linalg.norm(goals[:, None] - goals[None], axis=-1) + 9 * np.eye(6)
            if d.min() >= 0.8 and lambda2_of_positions(goals, 0.7, 2.3) >= 1.2:
                break
        goals = goals[rng.permutation(6)]
    else:
        ang = rng.uniform(0, 2 * np.pi) + np.arange(6) * np.pi / 3 + rng.uniform(-0.2, 0.2, 6)
        goals = rng.uniform(3.0, 4.0, (6, 1)) * np.column_stack([np.cos(ang), np.sin(ang)])
    robots = [
        {
            "id": i + 1,
            "start": {
                "x": float(starts[i, 0]),
                "y": float(starts[i, 1]),
                "theta_deg": float(rng.uniform(-180, 180)),
            },
            "goal": [float(goals[i, 0]), float(goals[i, 1])],
        }
        for i in range(6)
    ]
    return {
        "name": f"random-{'feasible' if feasible else 'infeasible'}-{seed}",
        "robots": robots,
        "control": {"k_c": 1.0, "k_f": 1.0, "k_a": 0.1, "alpha_bar": 1.0, "R": 0.7, "r": 0.4},
        "release": {"hold_s": 3.0},
        "duration_s": 30.0,
        "seed": seed,
    }




def grid_case(rows: int, cols: int, *, seed: int = 1, spacing: float = 0.75,
              duration: float = 60.0) -> dict:
    """rows × cols robots on a grid `spacing` apart; the goal: the same grid moved 0.5 m in a
    random direction (feasible: the shape and λ2 are kept). N = 25 is 5 × 5."""
    rng = np.random.default_rng(seed)
    ang = rng.uniform(0, 2 * np.pi)
    shift = 0.5 * np.array([np.cos(ang), np.sin(ang)])
    robots = []
    for i in range(rows * cols):
        x, y = (i % cols) * spacing, (i // cols) * spacing
        robots.append({
            "id": i + 1,
            "start": {"x": x, "y": y, "theta_deg": float(rng.uniform(-180, 180))},
            "goal": [x + float(shift[0]), y + float(shift[1])],
        })
    return {
        "name": f"grid{rows}x{cols}",
        "robots": robots,
        "control": {"k_c": 1.0, "k_f": 1.0, "k_a": 0.1, "alpha_bar": 0.5, "R": 0.7, "r": 0.4},
        "duration_s": duration,
        # λ2 of a sparse geometric graph is far below N: bound it by the degree instead of N.
        "estimator": {"lambda2_max": 6.5, "lambda_max": 13.0, "substeps": 2},
        "release": {"hold_s": 3.0},
        "seed": seed,
    }


def formation_grid(base: dict, rows: int = 10, cols: int = 10, *, spacing: float = 0.75,
                   shift: tuple[float, float] = (0.3, 0.0), duration: float = 30.0) -> dict:
    """configs/formation.yaml's experiment (`base`, its YAML dict) with its robots replaced by a
    rows × cols grid `spacing` apart, each robot's goal `shift` away: issue 19's 100 robots
    (10 × 10, 0.75 m, 0.3 m, 30 s), as tests/test_gain_scope.py builds them."""
    data = {key: value for key, value in base.items() if key not in ("robots", "paper")}
    data["name"] = f"{base.get('name', 'formation')}-grid{rows}x{cols}"
    data["description"] = (f"{base.get('name', 'formation')} with {rows * cols} robots on a "
                           f"{rows} x {cols} grid {spacing:g} m apart")
    data["robots"] = [
        {"id": cols * i + j + 1, "start": {"x": spacing * i, "y": spacing * j},
         "goal": [spacing * i + shift[0], spacing * j + shift[1]]}
        for i in range(rows) for j in range(cols)
    ]
    data["duration_s"] = duration
    return data
