"""Reproduce the figures of docs/experiments.md: every shipped config in the reference simulator.

    .venv/bin/python bench/experiments.py            # estimated λ2 (the real system)
    .venv/bin/python bench/experiments.py --oracle   # the same controller fed the true λ2
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from fiedler.agent.config import load_config
from fiedler.agent.sim.simulator import simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--oracle", action="store_true")
    args = ap.parse_args()
    print(
        "| config | λ2 start → final (min) | d_min [m] (r) | release [s] "
        "| final goal error mean / max [m] | max |λ̂2 − λ2| moving |"
    )
    print("|---|---|---|---|---|---|")
    for path in sorted(Path("configs").glob("*.yaml")):
        cfg = load_config(path)
        if args.oracle:
            cfg = cfg.with_overrides(sim={"oracle": True})
        res = simulate(cfg)
        errs = list(res.formation_errors().values())
        err = f"{np.mean(errs):.3f} / {np.max(errs):.3f}" if errs else "–"
        rel = res.released.all(axis=1)
        t_rel = f"{res.t[np.argmax(rel)]:.2f}" if rel.any() else "never"
        moving = res.released.any(axis=1)
        est_err = np.abs(res.lambda2_hat - res.lambda2[:, None])[moving]
        est = f"{est_err.max():.3f}" if est_err.size else "–"
        print(
            f"| {path.name} | {res.lambda2[0]:.3f} → {res.lambda2[-1]:.4f} "
            f"({np.nanmin(res.lambda2):.3f}) "
            f"| {np.nanmin(res.d_min):.3f} ({cfg.control.r}) | {t_rel} | {err} | {est} |"
        )


if __name__ == "__main__":
    main()
