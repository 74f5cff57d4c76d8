"""One link per transport in the fleet's Zenoh mesh (docs/decisions.md §45).

Two peers that both dial each other share one transport of two links. A partition past the
lease expires those links one at a time; the reconnect is merged into the stale transport and
its declarations are never sent again, so data flows one way only, for good (zenoh#2806; the
netns partition test lost robot 1's true poses that way). With Zenoh's default gossip strategy
most of a fleet's transports had two links; with fiedler's config none may: every peer dials
both rendezvous, and a rendezvous dials no peer it hears of (§48).
"""

from __future__ import annotations

import collections
import time
from contextlib import ExitStack
from pathlib import Path

import zenoh
from fiedler.agent.config import RuntimeConfig
from fiedler.agent.net.transport import free_tcp_ports, zenoh_config
from fiedler.agent.runtime.orchestrator import rendezvous_connects

N_PROCESSES = 14  # six robots' agents and bridges, the recorder and the mocap
MESH_TIMEOUT_S = 30.0  # a full mesh forms in ~1 s here; gossip retries every 1–4 s


def test_every_pair_of_a_fleets_processes_shares_a_single_link() -> None:
    ports = free_tcp_ports(N_PROCESSES)
    eps = [f"tcp/127.0.0.1:{p}" for p in ports]
    rendezvous = eps[:2]  # the recorder's and the mocap's, as `fiedler run` plans them
    with ExitStack() as stack:
        sessions = []
        for i, ep in enumerate(eps):
            cfg = zenoh_config(RuntimeConfig(), listen=[ep],
                               connect=rendezvous_connects(i, rendezvous) if i < 2
                               else rendezvous, rendezvous=i < 2)
            s = zenoh.open(cfg)
            stack.callback(s.close)
            sessions.append(s)
        deadline = time.monotonic() + MESH_TIMEOUT_S
        while time.monotonic() < deadline:
            if all(len(list(s.info.transports())) == N_PROCESSES - 1 for s in sessions):
                break
            time.sleep(0.05)
        zids = [str(s.info.zid()) for s in sessions]
        per_session = [collections.Counter(str(link.zid) for link in s.info.links())
                       for s in sessions]
    assert all(len(c) == N_PROCESSES - 1 for c in per_session), \
        f"no full mesh: {[len(c) for c in per_session]} peers each"
    # A rendezvous and a peer too (decisions §48): the rendezvous no longer dials the peers it
    # hears of, which raced their own dials (0–4 of 132 in 12 processes before).
    doubled = [(zids[i], z) for i, c in enumerate(per_session) for z, n in c.items() if n > 1]
    assert not doubled, f"{len(doubled)} of {N_PROCESSES * (N_PROCESSES - 1)} transports " \
        f"have 2 links"


def test_fiedler_run_makes_the_processes_every_child_dials_its_rendezvous(tmp_path) -> None:
    """`fiedler run`'s plan: the recorder and the mocap take --rendezvous, and every other
    child dials both of them, so neither needs to dial anyone it hears of (§48)."""
    from fiedler.agent.config import load_config
    from fiedler.agent.runtime.orchestrator import RunOptions, plan_children

    path = Path(__file__).resolve().parents[1] / "configs" / "formation.yaml"
    cfg = load_config(path)
    ports = free_tcp_ports(3 + 2 * len(cfg.robots))
    children, _ = plan_children(cfg, RunOptions(config_path=path), tmp_path / "r.mcap",
                                tmp_path, ports)
    rdv = [f"tcp/127.0.0.1:{p}" for p in ports[:2]]
    for child in children:
        dials = [child.argv[i + 1] for i, a in enumerate(child.argv) if a == "--connect"]
        if child.name in ("recorder", "mocap"):
            assert "--rendezvous" in child.argv, child.name
        else:
            assert "--rendezvous" not in child.argv, child.name
            assert all(any(ep.endswith(r.split("/")[-1]) for ep in dials) for r in rdv), \
                (child.name, dials)
