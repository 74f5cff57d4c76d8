"""Issue 10, items 1–2: fleet credentials and authorisation, with real certificates (made by
`fiedler keys init`) and real Zenoh peers against a real secured `fiedler run`.

The attacker is an ordinary Zenoh peer holding robot 3's *valid* agent certificate (the worst
insider short of the operator): it connects to the run's own endpoints and sends what issue 10's
attacks sent, with the project's own encoder. Every outcome is measured from the robots' true
poses and the events in the MCAP, and from the processes' own status records.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import re
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
import zenoh
from e2e_support import REPO, StatusBoard, TruthTap, kill_fleet, plain_config, wait_for
from fiedler.agent.config import load_config, parse_config
from fiedler.agent.log.reader import read_log
from fiedler.agent.net import wire
from fiedler.agent.net.estop import EstopSender
from fiedler.agent.net.security import (
    SecurityError,
    acl_rules,
    init_credentials,
    load_identity,
    tls_config,
)
from fiedler.agent.net.transport import free_tcp_ports

FOUR_HOLD = {
    "name": "secure_hold",
    "description": "4 robots holding still at their goals, security on",
    "robots": [
        {"id": 1, "start": {"x": 0.0, "y": 0.0, "theta_deg": 0}, "goal": [0.0, 0.0]},
        {"id": 2, "start": {"x": 0.8, "y": 0.0, "theta_deg": 90}, "goal": [0.8, 0.0]},
        {"id": 3, "start": {"x": 0.8, "y": 0.8, "theta_deg": 180}, "goal": [0.8, 0.8]},
        {"id": 4, "start": {"x": 0.0, "y": 0.8, "theta_deg": 270}, "goal": [0.0, 0.8]},
    ],
    "rate_hz": 100, "duration_s": 14, "seed": 3,
    "release": {"hold_s": 1.0, "window_s": 1.0},
    "security": {"credentials": "creds"},
}


def _cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "fiedler.agent.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def fleet_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("secure")
    (d / "secure_hold.yaml").write_text(yaml.safe_dump(FOUR_HOLD, sort_keys=False))
    r = _cli("keys", "init", str(d / "creds"), "--config", str(d / "secure_hold.yaml"))
    assert r.returncode == 0, r.stderr
    init_credentials(d / "other-ca", ["agent-3", "operator"])  # a second, foreign fleet
    return d


def _session(cn: str | None, creds: Path | None, *, connect: list[str], listen: list[str],
             acl: dict | None = None) -> zenoh.Session:
    c = plain_config(listen=listen, connect=connect)
    c.insert_json5("connect/exit_on_failure", "false")
    if creds is not None:
        if cn is None:  # TLS, trusts the fleet CA, but shows no certificate of its own
            c.insert_json5("transport/link/tls", json.dumps(
                {"root_ca_certificate": str(creds / "ca.pem"), "verify_name_on_connect": False}))
        else:
            c.insert_json5("transport/link/tls",
                           json.dumps(tls_config(load_identity(creds, cn))))
    if acl is not None:
        c.insert_json5("access_control", json.dumps(acl))
    return zenoh.open(c)


# ----------------------------------------------------------------------------- credentials


def test_keys_init_makes_one_owner_only_certificate_per_identity(fleet_dir: Path) -> None:
    creds = fleet_dir / "creds"
    assert stat.S_IMODE(creds.stat().st_mode) == 0o700
    names = {p.stem for p in creds.glob("*.pem")} - {"ca"}
    want = {f"{r}-{i}" for i in (1, 2, 3, 4) for r in ("agent", "bridge", "vcreate")} | {
        "mocap", "emulator", "recorder", "operator", "router"}
    assert names == want
    for p in creds.iterdir():
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
    for cn in want:
        assert load_identity(creds, cn).cn == cn
    # refuses to replace the CA by accident
    r = _cli("keys", "init", str(creds), "--config", str(fleet_dir / "secure_hold.yaml"))
    assert r.returncode == 2 and "--force" in r.stderr and "Traceback" not in r.stderr


def test_unusable_certificates_are_refused_in_one_line(fleet_dir: Path,
                                                       tmp_path: Path) -> None:
    creds = fleet_dir / "creds"
    with pytest.raises(SecurityError, match="expired on"):
        load_identity(creds, "agent-1", now=dt.datetime.now(dt.UTC) + dt.timedelta(days=400))
    with pytest.raises(SecurityError, match="missing"):
        load_identity(creds, "agent-9")
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for f in ("ca.pem",):
        (mixed / f).write_bytes((creds / f).read_bytes())
    for f in ("agent-3.pem", "agent-3.key"):
        (mixed / f).write_bytes((fleet_dir / "other-ca" / f).read_bytes())
    with pytest.raises(SecurityError, match="not issued by the fleet CA"):
        load_identity(mixed, "agent-3")
    (mixed / "agent-1.pem").write_bytes((creds / "agent-2.pem").read_bytes())
    (mixed / "agent-1.key").write_bytes((creds / "agent-2.key").read_bytes())
    with pytest.raises(SecurityError, match="not agent-1"):
        load_identity(mixed, "agent-1")
    # the commands: one line, exit 2, nothing started
    expired = tmp_path / "expired"
    init_credentials(expired, ["operator", "recorder", "mocap"], days=-0.01)
    cfg = dict(FOUR_HOLD, security={"credentials": str(expired)})
    path = tmp_path / "expired.yaml"
    path.write_text(yaml.safe_dump(cfg))
    r = _cli("run", str(path), "--no-status", "--out", str(tmp_path / "x.mcap"))
    assert r.returncode == 2, r.stdout + r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "expired on" in lines[0] and "Traceback" not in r.stderr, lines
    r = _cli("agent", str(path), "--id", "1", "--listen", "tls/127.0.0.1:0")
    assert r.returncode == 2 and "agent-1.pem is missing" in r.stderr, r.stderr
    assert len([ln for ln in r.stderr.splitlines() if ln.strip()]) == 1
    r = _cli("agent", str(fleet_dir / "secure_hold.yaml"), "--id", "1",
             "--listen", "tcp/127.0.0.1:0")
    assert r.returncode == 2 and "must be tls/" in r.stderr, r.stderr


def test_acl_is_keyed_on_common_names_never_zids(fleet_dir: Path) -> None:
    cfg = load_config(fleet_dir / "secure_hold.yaml")
    acl = acl_rules(cfg, wire.KeySpace("k"))
    assert acl["default_permission"] == "deny"
    for subject in acl["subjects"]:
        assert set(subject) == {"id", "cert_common_names"}, subject
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["agent-3-publish"]["key_exprs"] == [
        "fiedler/k/agent/3/out", "fiedler/k/agent/3/cmd", "fiedler/k/status/agent-3"]
    assert rules["operator-publish"]["key_exprs"] == ["fiedler/k/estop"]
    assert rules["mocap-publish"]["key_exprs"][0] == "fiedler/k/mocap"
    # nobody but the mocap publishes poses, nobody but the operator an estop
    for rid, r in rules.items():
        if rid.endswith("-publish") and rid != "mocap-publish":
            assert not any(k.endswith("/mocap") or k.endswith("/**") for k in r["key_exprs"]), rid
        if rid.endswith("-publish") and rid != "operator-publish":
            assert "fiedler/k/estop" not in r["key_exprs"], rid


# ----------------------------------------------------------------------------- a secured run


class Heard:
    """How many samples a session's subscriber received (of any key, any payload)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.n = 0

    def on_any(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.n += 1


def _rendezvous(out: Path) -> list[str]:
    """The run's own listen endpoints (recorder and mocap), from their command lines in the
    run's roster (logs/children.json: forked children share the orchestrator's /proc cmdline)."""
    roster = out.with_name(out.stem + "_report") / "logs" / "children.json"
    wait_for(roster.is_file, 30, "the run's roster")
    argv = {row["name"]: row["argv"] for row in json.loads(roster.read_text())}
    return [argv[name][argv[name].index("--listen") + 1] for name in ("recorder", "mocap")]


@pytest.mark.e2e
def test_only_credentialed_roles_act_on_a_secured_fleet(fleet_dir: Path,
                                                         tmp_path: Path) -> None:
    config = fleet_dir / "secure_hold.yaml"
    cfg = parse_config(FOUR_HOLD)
    creds = fleet_dir / "creds"
    fleet = f"s{os.urandom(5).hex()}"
    keys = wire.KeySpace(fleet)
    acl = acl_rules(cfg, keys)
    p_op = free_tcp_ports(1)[0]
    # the test's own session is the operator's: it watches status and sends the real estop
    op = _session("operator", creds, connect=[], listen=[f"tls/127.0.0.1:{p_op}"], acl=acl)
    tap = StatusBoard()
    op.declare_subscriber(keys.status("*"), tap.on_status)
    truth4 = TruthTap()  # robot 4's applied speed, from its true pose records
    op.declare_subscriber(keys.truth(4), truth4.on_sample)
    out = tmp_path / "run.mcap"
    run = subprocess.Popen(
        [sys.executable, "-m", "fiedler.agent.cli", "run", str(config), "--out", str(out),
         "--fleet", fleet, "--no-status", "--connect", f"tls/127.0.0.1:{p_op}"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    outsiders: list[tuple[str, zenoh.Session, Heard]] = []
    try:
        wait_for(lambda: tap.status("mocap").get("frame", -1) > 100, 60, "the secured run")
        rdv = _rendezvous(out)
        # 1. outsiders: plain TCP, TLS without a certificate, a certificate of another CA
        plain = [e.replace("tls/", "tcp/") for e in rdv]
        for what, s in (
                ("plain tcp", _session(None, None, connect=plain, listen=[])),
                ("tls, no certificate", _session(None, creds, connect=rdv, listen=[])),
                ("another CA", _session("agent-3", fleet_dir / "other-ca", connect=rdv,
                                        listen=[]))):
            t = Heard()
            s.declare_subscriber("**", t.on_any)
            outsiders.append((what, s, t))
        # 2. the insider: robot 3's valid agent certificate, its own config without any ACL
        att = _session("agent-3", creds, connect=rdv, listen=[])
        seen = Heard()
        att.declare_subscriber(f"{keys.ns}/**", seen.on_any)
        time.sleep(1.0)  # let the attacker meet the peers (gossip); nothing is waited on
        n_before = len(truth4.since(4))
        t_att = time.monotonic()
        n = 0
        while time.monotonic() - t_att < 3.0:  # 600 forged commands etc., as in issue 10
            n += 1
            now = time.time()
            att.put(keys.out(4), wire.encode_output(wire.encode(wire.Command(
                4, 10**6 + n, 10**6 + n, now, now, 0.3, 0.0))))
            att.put(keys.mocap, wire.encode_mocap_frame([wire.encode(wire.MocapPose(
                4, 10**6 + n, now, now, 5.0, 5.0, 0.0))]))
            att.put(keys.out(1), wire.encode_output(None, wire.encode(wire.AgentState(
                1, n, 10**6, now, now, 5.0, 5.0, 0.0, (1e9,) * 5, 1e9, True))))
            att.put(keys.estop, wire.encode(wire.Estop(True, now)))
            att.put(keys.status("mocap"), wire.encode(wire.Status(
                "mocap", {"role": "mocap", "state": "done"})))
            time.sleep(0.005)
        time.sleep(0.5)
        estopped = [i for i in cfg.robot_ids if tap.status(f"bridge-{i}").get("estop")]
        # 3. the operator's estop lands on every bridge, and its clear too
        sender = EstopSender(op, keys, frozenset(cfg.robot_ids))
        engaged = sender.send(True)
        cleared = sender.send(False)
        sender.close()
        connected = {what: len(list(s.info.peers_zid())) for what, s, _ in outsiders}
        received = {what: t.n for what, _, t in outsiders}
        rc = run.wait(90)
        output = run.stdout.read().decode() if run.stdout else ""
        att.close()
    finally:
        for _, s, _ in outsiders:
            s.close()
        if run.poll() is None:
            kill_fleet(fleet, run)
        op.close()
    assert connected == {"plain tcp": 0, "tls, no certificate": 0, "another CA": 0}, connected
    assert received == {"plain tcp": 0, "tls, no certificate": 0, "another CA": 0}, received
    assert seen.n > 0  # the insider does connect and read what an agent may read (mocap/3 …)
    assert estopped == [], f"the insider's estop stopped robots {estopped}"
    assert engaged.landed, engaged.describe()
    assert cleared.landed, cleared.describe()
    assert rc == 0, output  # the forged "done" did not end it; the checks passed
    summary = json.loads((tmp_path / "run_report" / "run.json").read_text())
    assert summary["outcome"] == "done"
    for i in cfg.robot_ids:
        b = summary["final_status"][f"bridge-{i}"]["counters"]
        assert b["estops"] == 1, (i, b)  # the operator's, never the insider's
    # robot 4 never applied a forged 0.3 m/s, not even for one frame (the holding controller
    # itself commands a few mm/s at most)
    attacked = [abs(p.v) for _, p in truth4.since(4)[n_before:]]
    assert len(attacked) > 100 and max(attacked) < 0.05, max(attacked, default=None)
    log = read_log(out)
    for r in cfg.robots:
        tp = log.robots[r.id].true_pose
        drift = np.hypot(tp.x - r.start.x, tp.y - r.start.y).max()
        # 600 forged commands moved a robot 0.96 m in issue 10; holding still under a loaded
        # machine's estimator lag moves one up to ~1 cm
        assert drift < 0.05, f"robot {r.id} moved {drift:.3f} m"
        pose = log.robots[r.id].pose
        assert np.hypot(pose.x - 5.0, pose.y - 5.0).min() > 1.0, f"a forged pose of {r.id}"
    est = log.robots[1].estimator
    assert np.nanmax(np.abs(est.lambda2_hat)) < 100, "the forged AgentState reached agent 1"
    assert np.all(log.fleet.lambda2 > 0)
    acks = [e for e in log.events if e.kind == "estop_ack"]
    assert len(acks) >= 2 * len(cfg.robots), acks
    # the forged mocap status never even reached the orchestrator (the ACL dropped it)
    assert not re.search(r"ignored a 'done'", output), output
