"""Lockstep on every shipped config, and lockstep through occlusions (issue 17).

`fiedler run CONFIG --clock lockstep` must never stall: every agent waits for its live peers'
states of the last state frame, so a robot that sends none must say so. Each shipped config
runs its first SHORT_S seconds here and equals `simulate` to 1e-9 (a config that holds its
robots longer, as Table V.1's 9 s, is held HELD_S here, so they move in lockstep too);
formation runs in full in test_e2e_runtime.py.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from e2e_support import REPO, Run, finish, lockstep_deviation, start_run
from fiedler.agent.config import load_config
from fiedler.agent.log.reader import read_log

pytestmark = pytest.mark.e2e

SHORT_S = 5.0  # section3_logdet stalled at 1.12 s; every config moves for ≥ 3 s of it
HELD_S = 2.0
SHIPPED = sorted(p.stem for p in (REPO / "configs").glob("*.yaml") if p.stem != "formation")
WAIT_S = 20.0
"""[s] each agent's lockstep wait here (the shipped 60 s would let a stalled run pass the
test's deadline only after minutes): far above a frame's worst time on a loaded 2-core
machine (tick_ms_max ≈ 70 ms in these runs), far below the run's own deadline below."""


def _short(tmp: Path, name: str, **changes: object) -> Path:
    data = yaml.safe_load((REPO / "configs" / f"{name}.yaml").read_text())
    data["duration_s"] = SHORT_S
    hold = (data.get("release") or {}).get("hold_s")
    if hold is not None and hold > HELD_S:
        data["release"] = {**data["release"], "hold_s": HELD_S}
    data.setdefault("runtime", {})["lockstep_timeout_s"] = WAIT_S
    for key, value in changes.items():
        data[key] = {**data.get(key, {}), **value} if isinstance(value, dict) else value
    config = tmp / f"{name}.yaml"
    config.write_text(yaml.safe_dump(data, sort_keys=False))
    return config


def _final_counters(run: Run) -> dict[str, dict[str, int]]:
    status = run.summary()["final_status"]
    return {k: v["counters"] for k, v in status.items() if k.startswith("agent-")}


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_config_runs_in_lockstep_and_equals_the_simulator(
    tmp_path: Path, name: str
) -> None:
    """section3_logdet stalled here: the mocap's gate took two robots 0.2 m apart for a bad
    label (its r is 0.05 m), and the peers of a robot without a pose waited for its state."""
    config = _short(tmp_path, name)
    run = start_run(tmp_path, config, "--clock", "lockstep", "--no-report")
    # A stall costs WAIT_S per state frame: two of them already exceed the margin left here
    # over an unstalled run (about SHORT_S + start-up on 2 cores).
    rc = finish(run, 6 * SHORT_S)
    assert rc == 0, run.output()
    cfg = load_config(config)
    assert lockstep_deviation(read_log(run.out), cfg) < 1e-9
    counters = _final_counters(run)
    assert counters and all(c["lockstep_timeouts"] == 0 for c in counters.values()), counters


def test_lockstep_rides_through_occlusions_without_waiting(tmp_path: Path) -> None:
    """Occluded robots command zero and send no state; they say so on the peers' key, so no
    agent waits WAIT_S for a state that will not come (before: 60 s per occluded frame)."""
    config = _short(tmp_path, "dragged", seed=3,
                    mocap={"dropout_probability": 0.01, "dropout_frames": 4})
    run = start_run(tmp_path, config, "--clock", "lockstep", "--no-report")
    finish(run, 6 * SHORT_S)  # its verdict may fail (robots held still): it must end
    counters = _final_counters(run)
    assert sum(c["occluded"] for c in counters.values()) >= 10, counters
    assert all(c["lockstep_timeouts"] == 0 for c in counters.values()), counters
    assert not read_log(run.out).truncated
