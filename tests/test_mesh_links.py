"""One link per transport in the fleet's Zenoh mesh (docs/decisions.md §45).

Two peers that both dial each other share one transport of two links. A partition past the
lease expires those links one at a time; the reconnect is merged into the stale transport and
its declarations are never sent again, so data flows one way only, for good (zenoh#2806; the
netns partition test lost robot 1's true poses that way). With Zenoh's default gossip strategy
most of a fleet's transports had two links; with fiedler's config none between two peers or
between the two rendezvous may.
"""

from __future__ import annotations

import collections
import time
from contextlib import ExitStack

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
                               connect=rendezvous_connects(i, rendezvous))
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
    # Left out, and counted in decisions §45: a rendezvous and a peer, both dialing when the
    # rendezvous hears of the peer through the other rendezvous before the peer's own dial
    # lands (0–4 of 132 in 12 processes; 2 of 182 here once, on a loaded CI machine).
    rdv = set(zids[:2])
    doubled = [(zids[i], z) for i, c in enumerate(per_session) for z, n in c.items()
               if n > 1 and not ((zids[i] in rdv) ^ (z in rdv))]
    assert not doubled, f"{len(doubled)} of {N_PROCESSES * (N_PROCESSES - 1)} transports " \
        f"between two peers or the two rendezvous have 2 links"
