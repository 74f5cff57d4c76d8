"""Record one key's TruePose records with the (system-wide) monotonic clock, for tests that
observe a robot from inside its own network namespace (tests/test_netns.py).

    python tests/tools/tap.py CONNECT_ENDPOINT FLEET ROBOT_ID OUT_FILE [SECURED_CONFIG]

With SECURED_CONFIG (a YAML with a `security:` section) it connects as the `operator`.

Writes one line per true pose: `t_mono v omega x y`, flushed; stops on SIGTERM.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time

import zenoh
from fiedler.agent.net import wire
from fiedler.agent.runtime.signals import signal_event


def main() -> None:
    endpoint, fleet, rid_arg, out = sys.argv[1:5]
    rid = int(rid_arg)
    keys = wire.KeySpace(fleet)
    if len(sys.argv) > 5:
        from fiedler.agent.config import load_config
        from fiedler.agent.net.security import session_security
        from fiedler.agent.net.transport import zenoh_config

        cfg = load_config(sys.argv[5])
        c = zenoh_config(cfg.runtime, connect=[endpoint],
                         security=session_security(cfg, sys.argv[5], "operator", keys))
    else:
        c = zenoh.Config()
        c.insert_json5("mode", '"peer"')
        c.insert_json5("connect/endpoints", json.dumps([endpoint]))
        c.insert_json5("scouting/multicast/enabled", "false")
    lock = threading.Lock()
    with signal_event([signal.SIGTERM]) as stop, open(out, "w") as f:
        def on(sample: zenoh.Sample) -> None:
            t = time.monotonic()
            rec, _ = wire.decode(sample.payload.to_bytes(), wire.MsgType.TRUE_POSE, rid)
            if isinstance(rec, wire.TruePose):
                with lock:
                    f.write(f"{t!r} {rec.v!r} {rec.omega!r} {rec.x!r} {rec.y!r}\n")
                    f.flush()

        session = zenoh.open(c)
        sub = session.declare_subscriber(keys.truth(rid), on)
        print("ready", flush=True)
        while not stop.wait(0.1):
            pass
        sub.undeclare()
        session.close()


if __name__ == "__main__":
    main()
