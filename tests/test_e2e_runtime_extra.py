"""End to end, the rest of issue 3's "Must show": the dragged robot from the MCAP alone, real
time against the simulator within a derived tolerance, the emergency stop, `fiedler router`.

Real OS processes on real Zenoh sessions; every test has its own fleet name and free ports and
waits on conditions with deadlines (tests/e2e_support.py).
"""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import zenoh
from e2e_support import (
    CONFIGS,
    REPO,
    RecordTap,
    finish,
    fleet_pids,
    monitor_for_run,
    plain_config,
    start_run,
    true_xy,
    wait_for,
)
from fiedler.agent.config import load_config
from fiedler.agent.core.graph import bump_derivative
from fiedler.agent.log.reader import read_log
from fiedler.agent.net import wire
from fiedler.agent.net.transport import free_tcp_ports

pytestmark = pytest.mark.e2e

DRAGGED = REPO / "configs" / "dragged.yaml"
FORMATION = CONFIGS / "runtime_three.yaml"
RT_COMPARE = CONFIGS / "runtime_rt_compare.yaml"

# dragged.yaml in the simulator (released at 0.01 s): true λ2 first < ᾱ at t = 3.44 s, robot 4
# dragged 10 cm by 3.9 s, λ2 within 1 % of its minimum 0.871 by 8.1 s; 12 s show all three.
DRAGGED_S = 12.0


def test_dragged_robot_waits_for_lambda2_below_alpha_bar(tmp_path: Path) -> None:
    """configs/dragged.yaml, lockstep: from the recorded MCAP alone, robot 4 (no goal) moves
    < 1 cm before the true λ2 first drops below ᾱ = 1, is then dragged along (> 10 cm), and
    min λ2 > 0.5 over the run (Fig. V.2/V.3)."""
    run = start_run(tmp_path, DRAGGED, "--clock", "lockstep", "--duration", str(DRAGGED_S),
                    "--no-report")
    rc = finish(run, 150)
    assert rc == 0, run.output()
    log = read_log(run.out)
    assert not log.truncated and log.source == "run"
    alpha_bar = log.config.control.alpha_bar
    assert alpha_bar == 1.0
    fl = log.fleet
    # the recorder is a best-effort observer (Zenoh drops to a slow subscriber): nearly all
    assert len(fl) >= 0.98 * round(DRAGGED_S * log.config.rate_hz)
    below = np.flatnonzero(fl.lambda2 < alpha_bar)
    assert below.size, f"λ2 never dropped below ᾱ (min {fl.lambda2.min():.3f})"
    t_drop = fl.t[below[0]]
    assert 1.0 < t_drop < DRAGGED_S - 5.0, t_drop
    for series in (log.robots[4].true_pose, log.robots[4].pose):  # truth and what mocap saw
        moved = np.hypot(series.x - series.x[0], series.y - series.y[0])
        before = moved[series.t <= t_drop]
        assert before.size > 100 and before.max() < 0.01, f"robot 4 moved {before.max():.4f} m"
        assert moved.max() > 0.10, f"robot 4 was not dragged ({moved.max():.3f} m)"
    assert fl.lambda2.min() > 0.5, f"min λ2 {fl.lambda2.min():.3f}"


@dataclass
class FrameWatch(RecordTap):
    """The mocap frames seen on the test's own session (`keys.mocap`), robot 1's pose."""

    expected: wire.MsgType = wire.MsgType.MOCAP_POSE

    def now(self) -> int:
        """The latest frame seen so far (-1 before the first)."""
        return max((p.frame for _, p in self.since(1)), default=-1)

    def series(self) -> tuple[np.ndarray, np.ndarray]:
        """Every frame seen, in order, and its capture stamp (from its first copy)."""
        stamps: dict[int, float] = {}
        for _, p in self.since(1):
            stamps.setdefault(p.frame, p.t_capture)
        fr = np.array(sorted(stamps), dtype=float)
        return fr, np.array([stamps[int(f)] for f in fr])


def test_real_time_run_agrees_with_the_simulator_within_the_timing_bound(tmp_path: Path) -> None:
    """Real-time `fiedler run` vs `simulator.simulate` on the same config and seed.

    Where the two differ (docs/runtime.md, "Lockstep"): the simulator applies command n over
    exactly [n·dt, (n+1)·dt]; in real time command n starts δ_n later, δ_n = mocap sampling of
    the 200 Hz truth (≤ 5 ms) + frame → wheels latency + any frames the mocap skipped (the
    previous command runs on meanwhile). Peer states may be 1–3 frames old instead of exactly 1.

    Bound. Write the velocity vector u(t) = v(cos θ, sin θ). Over frames 0..N the position
    difference telescopes: Δx(N) = Σ_n (u_{n−1} − u_n)·δ_n + u_N·δ_N, so
    |Δx| ≤ (TV(u) + v_max)·δ_max with TV(u) = Σ|u_n − u_{n−1}| of the simulated run (speed up and
    down, and the turns). It does not grow with time, and the feedback only shrinks it (the
    formation law is a gradient flow towards the goal). The peer-age difference does not enter
    when the peers do not influence the command: β2 = 0 (λ̂2 ≥ ᾱ) and no pair closer than R
    (no avoidance); the test checks both from the MCAP. δ_max is measured from the run: the
    spread of the frames' lateness against the ideal grid t_0 + n·dt (from the mocap's capture
    stamps, which this test receives; a skipped frame shows as lateness), plus 5 ms (truth
    integration step) plus 10 ms frame → wheels latency (p99 of bench/latency.py,
    docs/runtime.md "Benchmarks", with margin).
    For 0.3 m/s, TV ≈ 0.6 + 0.3·Σ|Δθ| ≈ 1.5 m/s and δ_max = 25 ms this is ≈ 4.5 cm.
    λ2: Weyl's inequality and Gershgorin on ΔL give |Δλ2| ≤ 2·max_i Σ_j|Δa_ij| ≤
    4(N−1)·max|ψ'|·ε for positions within ε (max over the distances visited ± 2ε). Final
    positions: both runs end at rest at the goal (the law's fixed point), within 1 cm.
    The release frame must be the same in both up to frames the mocap skipped before it (the
    hold is counted in ticks); the comparison shifts the run by that many frames. The config
    releases by hold time: the settling test on λ̂2 would make the release depend on message
    timing, which real time does not reproduce.
    """
    from fiedler.agent.sim.simulator import simulate

    cfg = load_config(RT_COMPARE)
    gen = monitor_for_run(tmp_path, RT_COMPARE, "--no-report")
    try:
        mon, run = next(gen)
        watch = FrameWatch()
        sub = mon.session.declare_subscriber(mon.keys.mocap, watch.on_sample)
        rc = finish(run, 90)
        sub.undeclare()
    finally:
        gen.close()
    assert rc == 0, run.output()
    sim = simulate(cfg, engine="per-agent")
    log = read_log(run.out)
    dt = 1.0 / cfg.rate_hz
    v_max = cfg.limits.v_max

    # preconditions of the bound, from the MCAP: peers never influenced the commands
    for rid in cfg.robot_ids:
        diag = log.robots[rid].diagnostics  # before release the robot holds still anyway
        moving = np.asarray(diag["released"], dtype=bool)
        assert moving.sum() >= 2 * cfg.runtime.diag_hz  # released for at least 2 s
        assert np.all(np.asarray(diag["beta2"])[moving] == 0.0), f"robot {rid}: β2 ≠ 0"
    assert np.nanmin(log.fleet.d_min) > cfg.control.R
    assert np.all(sim.lambda2 > cfg.control.alpha_bar)

    # The release: after hold_s counted in the agent's own ticks, so frames the mocap skipped
    # before it (an overloaded machine) delay it by as many frames; one shift s for the fleet.
    shifts = []
    for k, rid in enumerate(sim.ids):
        est = log.robots[rid].estimator
        f_rt = round(est.t[np.argmax(est.released)] / dt)
        shifts.append(f_rt - int(np.argmax(sim.released[:, k])))
    shift = int(np.median(shifts))
    assert 0 <= shift <= 20 and all(abs(x - shift) <= 1 for x in shifts), shifts
    f_release = int(np.argmax(sim.released[:, 0])) + shift

    # δ_max: how late each frame from the release on was sampled against the ideal grid
    # t_0 + n·dt (the mocap's capture stamps, seen by this test; a skipped frame shows as the
    # next frame's lateness), plus the truth step and the frame → wheels latency.
    fr, t_cap = watch.series()
    assert len(fr) > 0.8 * cfg.duration_s * cfg.rate_hz
    late = (t_cap - fr * dt)[fr >= f_release]
    delta_max = float(late.max() - late.min()) + 0.005 + 0.010
    assert delta_max <= 0.1, f"frames up to {1e3 * delta_max:.0f} ms late: machine overloaded?"
    frames = np.rint(log.fleet.t / dt).astype(int) - shift
    u = sim.command[:, :, :1] * np.stack([np.cos(sim.pose[:, :, 2]),
                                           np.sin(sim.pose[:, :, 2])], axis=-1)
    tv = float(np.linalg.norm(np.diff(u, axis=0), axis=-1).sum(axis=0).max())
    eps = (tv + v_max) * delta_max + v_max * dt  # + one frame of per-robot release offset
    worst = 0.0
    for k, rid in enumerate(sim.ids):
        rl = log.robots[rid]
        f = np.clip(np.rint(rl.pose.t / dt).astype(int) - shift, 0, None)
        ok = f < len(sim.pose)
        dev = np.hypot(rl.pose.x[ok] - sim.pose[f[ok], k, 0], rl.pose.y[ok] - sim.pose[f[ok], k, 1])
        worst = max(worst, float(dev.max()))
        assert dev.max() <= eps, (
            f"robot {rid}: {dev.max():.4f} m from the simulator at t = "
            f"{rl.pose.t[ok][dev.argmax()]:.2f} s > bound {eps:.4f} m "
            f"(TV {tv:.2f} m/s, δ_max {1e3 * delta_max:.0f} ms)")
        final = math.hypot(rl.pose.x[-1] - sim.final_pose[k, 0],
                           rl.pose.y[-1] - sim.final_pose[k, 1])
        assert final < 0.01, f"robot {rid}: final positions {final:.4f} m apart"

    # max |ψ'| over the pair distances the simulated run visits, widened by 2ε (mean-value
    # theorem: Δa_ij = ψ'(ξ)·Δd_ij with |Δd_ij| ≤ 2ε and ξ between the two runs' distances)
    xy = sim.pose[:, :, :2]
    pair = np.linalg.norm(xy[:, :, None, :] - xy[:, None, :, :], axis=-1)
    pair = pair[:, ~np.eye(len(cfg.robots), dtype=bool)]
    d = np.linspace(pair.min() - 2 * eps, pair.max() + 2 * eps, 20001)
    lip = float(np.abs(bump_derivative(d, cfg.control.rho1, cfg.control.rho2)).max())
    tol_l2 = 4 * (len(cfg.robots) - 1) * lip * eps
    # only frames with every robot's pose in the log: the recorder computes /fleet/connectivity
    # from the poses it has, and may lack one at the very first frame (seen: λ2 of 2 robots)
    complete = set.intersection(*(set(np.rint(log.robots[r].pose.t / dt).astype(int).tolist())
                                  for r in cfg.robot_ids))
    ok = np.isin(frames + shift, list(complete))
    frames = np.clip(frames, 0, None)
    ok &= frames < len(sim.lambda2)
    dl2 = np.abs(log.fleet.lambda2[ok] - sim.lambda2[frames[ok]])
    assert dl2.max() <= tol_l2, f"λ2 differs by {dl2.max():.4f} > {tol_l2:.4f}"
    print(f"real time vs simulator: worst {worst * 1e3:.1f} mm (bound {eps * 1e3:.1f} mm, "
          f"TV {tv:.2f} m/s, δ_max {delta_max * 1e3:.0f} ms); |Δλ2| {dl2.max():.4f} "
          f"(bound {tol_l2:.4f}); release shift {shift} frames")


def test_estop_stops_every_robot_and_the_run_survives(tmp_path: Path) -> None:
    """Real time. While the robots drive, an Estop on `<ns>/estop` puts every bridge in
    `estop` with zero applied within the deadman time, and the recorded truth stands still
    from then on; releasing it lets them drive again; no process dies and `run` exits 0."""
    cfg = load_config(FORMATION)
    deadman = cfg.bridge.deadman_s
    # 14 s: under load the release can come late; the robots must still have 1 s to drive
    # again after the estop is lifted.
    gen = monitor_for_run(tmp_path, FORMATION, "--duration", "14", "--no-report")
    try:
        mon, run = next(gen)
        watch = FrameWatch()
        sub = mon.session.declare_subscriber(mon.keys.mocap, watch.on_sample)
        wait_for(lambda: all(mon.driving(i, 0.05) for i in (1, 2, 3)), 40,
                 "all three robots driving")
        # Releases differ by up to a second or so (message timing): give the last one 0.5 s of
        # driving before the estop, so "moving before" is a fact and not a race.
        f_driving = watch.now()
        wait_for(lambda: watch.now() > f_driving + 50, 10, "0.5 s of driving")
        bridges = [f"bridge-{i}" for i in cfg.robot_ids]
        t0 = time.monotonic()
        mon.session.put(mon.keys.estop, wire.encode(wire.Estop(True, time.time())))
        wait_for(lambda: all(mon.status(b).get("state") == "estop"
                             and mon.status(b).get("applied") == [0.0, 0.0] for b in bridges),
                 deadman + 1.0 / cfg.runtime.status_hz + 0.5, "every bridge in estop, zero applied")
        t_seen = time.monotonic() - t0
        f_engaged = watch.now()
        wait_for(lambda: watch.now() > f_engaged + 80, 10, "0.8 s of frames under estop")
        assert len(fleet_pids(run.fleet)) == 2 * len(cfg.robots) + 2  # nobody died of it
        mon.session.put(mon.keys.estop, wire.encode(wire.Estop(False, time.time())))
        wait_for(lambda: all(mon.status(b).get("state") != "estop" for b in bridges), 5,
                 "bridges out of estop")
        rc = finish(run, 60)
        sub.undeclare()
    finally:
        gen.close()
    assert rc == 0, run.output()
    summary = run.summary()
    assert not summary["died"] and not summary["unclean_stop"], summary
    for b in bridges:
        assert summary["final_status"][b]["counters"]["estops"] == 1
    log = read_log(run.out)
    ev = [(e.t, e.message) for e in log.events if e.kind == "estop"]
    assert [m for _, m in ev] == ["engaged", "released"], ev
    (t_on, _), (t_off, _) = ev
    for rid in cfg.robot_ids:
        t, xy = true_xy(log, rid)
        # The event stamp can trail the real estop by a few frames (see below): look at the
        # second before it, not at its last 0.1 s.
        moving = xy[(t > t_on - 1.0) & (t < t_on - 0.1)]
        assert np.ptp(moving, axis=0).max() > 0.01, f"robot {rid} was not moving before estop"
        # Events are stamped when the recorder handles them, a few frames late under load.
        held = xy[(t >= t_on + deadman) & (t <= t_off - 0.1)]
        assert len(held) > 40, len(held)
        assert np.ptp(held, axis=0).max() < 1e-9, f"robot {rid} moved under estop"
        after = xy[(t > t_off) & (t < t_off + 1.0)]
        assert np.ptp(after, axis=0).max() > 0.005, f"robot {rid} did not drive again"
    assert t_seen < deadman + 1.0 / cfg.runtime.status_hz + 0.5


def _session(mode: str, connect: str) -> zenoh.Session:
    """A session that meets only the router: a peer listens nowhere."""
    return zenoh.open(plain_config(mode, connect=[connect],
                                   listen=[] if mode == "peer" else None))


@pytest.mark.light  # one router process and two sessions of this test
def test_router_relays_between_client_and_peer_and_exits_0_on_sigterm() -> None:
    """`fiedler router` + a client session and a peer session that connect only to the router
    (no listener, no multicast): messages go both ways through it; SIGTERM → exit 0."""
    port = free_tcp_ports(1)[0]
    ep = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "fiedler.agent.cli", "router", "--listen", ep],
                              cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    sessions: list[zenoh.Session] = []
    try:
        assert router.stdout is not None
        first: list[str] = []
        reader = threading.Thread(  # the router prints this line once it listens
            target=lambda: first.append(router.stdout.readline().decode()), daemon=True)
        reader.start()
        reader.join(20)
        assert first and "listening" in first[0], first
        key = f"fiedler/r{uuid.uuid4().hex[:8]}"
        got: dict[str, list[bytes]] = {"a": [], "b": []}
        lock = threading.Lock()

        def sink(name: str) -> Callable[[zenoh.Sample], None]:
            def cb(sample: zenoh.Sample) -> None:
                with lock:
                    got[name].append(sample.payload.to_bytes())
            return cb

        a, b = _session("client", ep), _session("peer", ep)
        sessions += [a, b]
        subs = [a.declare_subscriber(f"{key}/to_a", sink("a")),
                b.declare_subscriber(f"{key}/to_b", sink("b"))]
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:  # re-send until the routes exist
            b.put(f"{key}/to_a", b"hello a")
            a.put(f"{key}/to_b", b"hello b")
            with lock:
                if got["a"] and got["b"]:
                    break
            time.sleep(0.05)
        with lock:
            assert got["a"] and set(got["a"]) == {b"hello a"}, got
            assert got["b"] and set(got["b"]) == {b"hello b"}, got
        for s in subs:
            s.undeclare()
        router.send_signal(signal.SIGTERM)
        rc = router.wait(10)
        assert rc == 0, router.stdout.read().decode()
    finally:
        for s in sessions:
            s.close()
        if router.poll() is None:
            router.kill()
            router.wait(5)
