"""End to end over the hardware path (issue 4): `fiedler run --backend virtual-create --mocap
vicon-udp` drives every robot through the real serial bytes (CreateBackend ↔ a byte-exact
virtual Create on a pty) and every pose through real Tracker UDP datagrams (Vicon emulator →
ViconUdpSource → sanity gate), as separate OS processes on real Zenoh sessions.

Each test has its own fleet namespace (hence its own Zenoh keys) and free ports chosen by
`fiedler run`, and waits only on process exit with a deadline. Checks come from the recorded
MCAP (agent.log.reader.read_log), run.json and the per-process logs.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from e2e_support import kill_fleet
from fiedler.agent.config import ExperimentConfig, load_config, parse_config
from fiedler.agent.log.reader import read_log

pytestmark = pytest.mark.e2e

REPO = Path(__file__).resolve().parents[1]
FORMATION = REPO / "configs" / "formation.yaml"
THREE = Path(__file__).parent / "configs" / "runtime_three.yaml"
HW = ("--backend", "virtual-create", "--mocap", "vicon-udp")


# ----------------------------------------------------------------------------- helpers


def write_config(base: Path, tmp: Path, **changes: Any) -> tuple[Path, ExperimentConfig]:
    """A validated copy of `base` with top-level sections merged from `changes`."""
    data = load_config(base).model_dump(mode="json")
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key] = {**data[key], **value}
        else:
            data[key] = value
    cfg = parse_config(data)
    path = tmp / f"{cfg.name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path, cfg


def run_fleet(tmp: Path, config: Path, *args: str, timeout: float) -> tuple[int, str, Path, str]:
    """`fiedler run CONFIG --backend virtual-create --mocap vicon-udp ...` to completion.

    Returns (exit code, output, MCAP path, fleet). On timeout everything is killed and the
    test fails; either way no process of the fleet may be left.
    """
    fleet = f"hw{uuid.uuid4().hex[:10]}"
    out = tmp / "run.mcap"
    argv = [sys.executable, "-m", "fiedler.agent.cli", "run", str(config), *HW, "--out", str(out),
            "--fleet", fleet, "--no-status", *args]
    proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        output, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        kill_fleet(fleet, proc)
        proc.communicate()
        pytest.fail(f"fiedler run did not end within {timeout} s")
    left = kill_fleet(fleet)
    assert not left, f"orphan processes after fiedler run: {left}"
    return proc.returncode, output.decode(errors="replace"), out, fleet


def report(out: Path) -> dict[str, Any]:
    return json.loads((out.with_name(out.stem + "_report") / "run.json").read_text())


def load_note(out: Path) -> str:
    """The agents' missed-frame counters, to tell a controller failure from a starved machine
    (2 shared cores; 21 processes here)."""
    try:
        final = report(out)["final_status"]
    except (OSError, ValueError, KeyError):
        return "(no run.json)"
    parts = []
    for name, st in sorted(final.items()):
        if name.startswith("agent-"):
            c = st.get("counters", {})
            parts.append(f"{name}: ticks {c.get('ticks')}, mocap_overflow "
                         f"{c.get('mocap_overflow')}, stale_dropped {c.get('stale_dropped')}")
    return "; ".join(parts)


def emulator_stale(out: Path) -> int:
    """Subject-frames the Vicon emulator left out for stale truth: its exit line, a warning
    when there were any (at the default log level none is printed for zero)."""
    log = (out.with_name(out.stem + "_report") / "logs" / "vicon-emulator.log").read_text()
    found = re.findall(r"(\d+) subject-frames left out for stale truth", log)
    return int(found[-1]) if found else 0


def vcreate_exit_line(out: Path, rid: int) -> str:
    log = (out.with_name(out.stem + "_report") / "logs" / f"vcreate-{rid}.log").read_text()
    lines = [ln for ln in log.splitlines() if ln.startswith("virtual create stopped:")]
    assert lines, f"vcreate-{rid} never reported how it was left:\n{log[-2000:]}"
    return lines[-1]


# ----------------------------------------------------------------------------- tests


HEAVY = os.environ.get("FIEDLER_HEAVY_E2E") == "1"


@pytest.mark.parametrize(
    ("base_config", "duration"),
    [
        pytest.param(THREE, 12.0, id="three-robots"),
        # The six-robot experiment runs 21 processes at 100 Hz, about 1.9 of CI's 2 cores: in
        # the full suite it starved its estimators (stale neighbour data, no release) in 2 of
        # 3 runs, while it passes on a quiet machine. It runs with FIEDLER_HEAVY_E2E=1.
        pytest.param(FORMATION, 20.0, id="six-robots", marks=pytest.mark.skipif(
            not HEAVY, reason="21 processes at 100 Hz: set FIEDLER_HEAVY_E2E=1 (quiet machine)")),
    ],
)
def test_formation_over_serial_and_vicon_udp_meets_the_loopback_checks(
    tmp_path: Path, base_config: Path, duration: float
) -> None:
    """A formation experiment through serial bytes and Tracker datagrams (hold 2 s; robots
    with id ≥ 2 of three, or ≥ 4 of six, made Create 2 so both stop sequences are exercised)
    from the MCAP alone: true λ2 > 0 at every frame, d_min > r, every robot within 5 cm of its
    goal; exit 0, no orphans; and each bridge, stopped by `run` before its virtual Create, left
    the robot with zero wheels, Passive and (Create 2) Stop on the wire."""
    base = load_config(base_config)
    first_create2 = 4 if len(base.robots) > 3 else 2
    robots = [{**r.model_dump(mode="json"),
               "model": "create2" if r.id >= first_create2 else "create1"}
              for r in base.robots]
    config, cfg = write_config(base_config, tmp_path, name=f"{base.name}_hw", robots=robots,
                               release={"hold_s": 2.0}, duration_s=duration)
    rc, output, out, _ = run_fleet(tmp_path, config, timeout=110)
    assert rc == 0, output + load_note(out)

    log = read_log(out)
    assert not log.truncated and log.source == "run"
    n_frames = round(cfg.duration_s * cfg.rate_hz)
    # one connectivity record per mocap frame logged; under load the adapter skips to the
    # newest datagram (counted as frame gaps), so experiment time may outrun the frame count
    assert len(log.fleet) >= 0.8 * n_frames and log.fleet.t[-1] >= 0.95 * cfg.duration_s
    assert np.all(log.fleet.lambda2 > 0.0), f"min true λ2 {np.nanmin(log.fleet.lambda2)}"
    assert np.nanmin(log.fleet.d_min) > cfg.control.r
    for r in cfg.robots:
        p = log.robots[r.id].pose
        assert r.goal is not None
        err = math.hypot(p.x[-1] - r.goal[0], p.y[-1] - r.goal[1])
        assert err < 0.05, f"robot {r.id} ends {err:.3f} m from its goal; {load_note(out)}"
        moved = math.hypot(p.x[-1] - r.start.x, p.y[-1] - r.start.y)
        assert moved > 0.2, f"robot {r.id} barely moved ({moved:.3f} m)"

    summary = report(out)
    mocap = summary["final_status"]["mocap"]
    # the poses came through the Tracker datagram parser, and none was malformed
    assert mocap["source"]["datagrams"] >= n_frames and mocap["source"]["malformed"] == 0
    gate = mocap["gate"]
    assert gate["jump_rejected"] == 0 and gate["acquire_rejected"] == 0
    # Every subject of every frame the gate saw was published or reported occluded, and an
    # occluded one is a subject the emulator left out because its truth was older than 0.1 s
    # (a loaded machine: a real Tracker never reports a pose it has not measured). How many
    # that is depends on the load; the goal checks above say the robots got enough poses.
    frames_used = gate["frames"] - gate["frames_out_of_order"]
    assert gate["published"] + gate["occluded"] == frames_used * len(cfg.robots), gate
    assert gate["occluded"] <= emulator_stale(out), gate
    for r in cfg.robots:
        backend = summary["final_status"][f"bridge-{r.id}"]["backend"]
        assert backend["counters"]["frames"] > 0  # OI sensor stream parsed over the pty
        assert backend["counters"]["corrupt_frames"] == 0
        line = vcreate_exit_line(out, r.id)
        expected = "mode off" if r.model == "create2" else "mode passive"
        assert expected in line and "wheels 0/0 mm/s" in line, line
        last = line.split("last commands:")[1]
        cmds = [c.strip() for c in last.split("|")]
        assert "128" in cmds, line  # Passive
        assert ("173" in cmds) == (r.model == "create2"), line  # Stop: Create 2 only
        assert summary["exit_codes"][f"vcreate-{r.id}"] == 0


def test_occluded_body_gets_no_pose_and_its_robot_stops(tmp_path: Path) -> None:
    """The emulator leaves create1 out of the frames captured from 2.5 s to 4.0 s (while it
    drives at ≈ 0.2 m/s): no pose of robot 1 is published or recorded in that window, its
    agent commands zero, its bridge holds zero, its true pose stands still; the others go on."""
    t0, t1 = 2.5, 4.0
    config, cfg = write_config(
        THREE, tmp_path, name="three_occluded",
        mocap={"vicon_emulator": {"occlusions": [f"create1:{t0}:{t1}"]}})
    rc, output, out, _ = run_fleet(tmp_path, config, timeout=90)
    log = read_log(out)
    assert not log.truncated

    slack = 0.1  # [s] frames in flight and the command/deadman path
    pose1 = log.robots[1].pose
    inside = (pose1.t >= t0 + slack) & (pose1.t < t1 - slack)
    assert not inside.any(), f"robot 1 had {inside.sum()} poses while occluded"
    assert ((pose1.t > t0 - 0.5) & (pose1.t < t0)).any()  # it was seen right before
    assert (pose1.t > t1 + 0.5).any()  # and again after the occlusion
    for rid in (2, 3):  # the other bodies stay visible
        p = log.robots[rid].pose
        assert ((p.t >= t0) & (p.t < t1)).sum() > 0.5 * (t1 - t0) * cfg.rate_hz

    cmd = log.robots[1].command
    during = (cmd.t >= t0 + slack) & (cmd.t < t1 - slack)
    assert during.sum() > 0.5 * (t1 - t0) * cfg.rate_hz  # the agent kept answering frames
    assert np.all(cmd.v[during] == 0.0) and np.all(cmd.omega[during] == 0.0)
    before = (cmd.t > t0 - 0.5) & (cmd.t < t0)
    assert np.abs(cmd.v[before]).max() > 0.05  # it was driving when the body vanished

    bridge = [s for s in log.statuses if s.process == "bridge-1"
              and t0 + 0.3 <= s.t < t1 - slack]
    assert bridge, "no bridge-1 status recorded during the occlusion"
    for s in bridge:
        last = s.fields.get("last_cmd") or {}
        assert last.get("v") == 0.0 and last.get("omega") == 0.0, s.fields
        assert s.fields.get("state") in ("zero", "deadman"), s.fields

    tp = log.robots[1].true_pose
    still = (tp.t >= t0 + 0.3) & (tp.t < t1 - slack)
    assert still.sum() > 10
    xy = np.column_stack([tp.x[still], tp.y[still]])
    assert np.ptp(xy, axis=0).max() < 2e-3, "robot 1 moved while its body was occluded"

    mocap = report(out)["final_status"]["mocap"]
    n_occ = (t1 - t0) * cfg.rate_hz
    assert mocap["source"]["occluded_missing"] >= 0.9 * n_occ
    assert mocap["counters"]["occluded"] >= 0.9 * n_occ
    assert rc == 0, output  # the fleet stayed connected and collision-free throughout


@pytest.mark.light
def test_emulator_leaves_out_a_body_whose_truth_is_stale() -> None:
    """A stalled world must look like an occlusion, not like a fresh pose followed by a jump
    (which the gate would quarantine): the cache drops truths older than max_age_s."""
    from fiedler.agent.core.state import Pose2D
    from fiedler.agent.net.wire import TruePose, encode
    from fiedler.mocap.vicon_emulator import TruePoseCache

    now = [100.0]
    cfg = load_config(THREE)
    cache = TruePoseCache(cfg, max_age_s=0.1, clock=lambda: now[0])
    for rid in (1, 2):
        cache.on_sample(cache.keys.truth(rid), encode(TruePose(rid, 0, 0.0, rid, 0, 0, 0, 0)))
    now[0] += 0.05
    cache.on_sample(cache.keys.truth(1), encode(TruePose(1, 1, 0.01, 1.5, 0, 0, 0, 0)))
    assert cache.poses() == {"create1": Pose2D(1.5, 0, 0), "create2": Pose2D(2, 0, 0)}
    now[0] += 0.07  # robot 2's truth is 0.12 s old now, robot 1's 0.07 s
    assert cache.poses() == {"create1": Pose2D(1.5, 0, 0)} and cache.stale == 1


@pytest.mark.light
def test_lockstep_with_hardware_backends_is_refused_clearly() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "fiedler.agent.cli", "run", str(THREE), *HW, "--clock", "lockstep",
         "--no-status", "--fleet", f"hw{uuid.uuid4().hex[:10]}"],
        cwd=REPO, capture_output=True, text=True, timeout=30)
    text = re.sub(r"\s+", " ", proc.stdout + proc.stderr)
    assert proc.returncode == 2
    assert "--clock lockstep needs --backend loopback --mocap sim" in text
    assert "Traceback" not in text


@pytest.mark.light
def test_virtual_create_config_without_id_is_a_clear_error(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "fiedler.agent.cli", "virtual-create", str(THREE),
         "--link", str(tmp_path / "vc")],
        cwd=REPO, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2
    assert "CONFIG and --id go together" in proc.stderr and "Traceback" not in proc.stderr
