"""The live status table of `fiedler run` (rich), built from the processes' Status records."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from rich.markup import escape
from rich.table import Table


def _f(v: Any, fmt: str = "{:.3f}") -> str:
    if isinstance(v, bool) or v is None:
        return "–" if v is None else str(v)
    if isinstance(v, int | float):
        return "–" if not math.isfinite(float(v)) else fmt.format(v)
    return str(v)


def status_table(
    robot_ids: list[int],
    statuses: Mapping[str, dict[str, Any]],
    ages: Mapping[str, float],
    *,
    title: str,
    dead: set[str] | None = None,
) -> Table:
    """One row per robot (agent and bridge), then the mocap and the recorder.

    statuses: process name → latest status body; ages: process name → seconds since it.
    """
    dead = dead or set()
    t = Table(title=title, expand=False)
    for col in ("robot", "state", "λ̂2", "estimate", "x [m]", "y [m]", "θ [rad]", "v [m/s]",
                "ω [rad/s]", "nbrs", "age [fr]", "bridge", "rejects"):
        t.add_column(escape(col), justify="right")  # keep "[fr]": no markup
    for rid in robot_ids:
        a = statuses.get(f"agent-{rid}", {})
        b = statuses.get(f"bridge-{rid}", {})
        pose = a.get("pose") or [None, None, None]
        state = "DEAD" if f"agent-{rid}" in dead else a.get("state", "…")
        bstate = "DEAD" if f"bridge-{rid}" in dead else b.get("state", "…")
        rej = (a.get("rejects_total") or 0) + (b.get("rejects_total") or 0)
        age = ages.get(f"agent-{rid}")
        if age is not None and age > 2.0 and state != "DEAD":
            state = f"{state} (silent {age:.0f}s)"
        t.add_row(
            str(rid), str(state), _f(a.get("lambda2_hat")), _health(a), _f(pose[0]), _f(pose[1]),
            _f(pose[2], "{:.2f}"), _f(a.get("v")), _f(a.get("omega")),
            _f(a.get("n_neighbors"), "{:d}"), _f(a.get("msg_age_frames"), "{:d}"),
            str(bstate), str(rej),
        )
    m = statuses.get("mocap", {})
    r = statuses.get("recorder", {})
    faults = _faults(robot_ids, statuses)
    estopped = [rid for rid in robot_ids if statuses.get(f"bridge-{rid}", {}).get("estop")]
    t.caption = (
        # frames sent of the run's total: the frame *number* also counts the frames the mocap
        # skipped when it overran, and ran past the total ("frame 2190/2000", issue 18)
        f"mocap: {m.get('state', '…')} frame {m.get('frames', m.get('frame', '–'))}"
        f"{'/' + str(m['max_frames']) if m.get('max_frames') else ''}   "
        f"recorder: {r.get('state', '…')} ({sum((r.get('counts') or {}).values())} records)"
        f"{faults}"
        + (f"   ESTOPPED: robots {', '.join(map(str, estopped))}" if estopped else "")
    )
    return t


def _health(agent: dict[str, Any]) -> str:
    """"ok" or the reasons the estimate is not trusted (agent.core.tick.HEALTH_NAMES)."""
    if "trusted" not in agent:
        return "…"
    if agent["trusted"]:
        return "ok"
    return ",".join(agent.get("health") or ["untrusted"])


def _faults(robot_ids: list[int], statuses: Mapping[str, dict[str, Any]]) -> str:
    """Caption part for injected network faults: peer messages dropped / delayed so far."""
    dropped = delayed = 0
    for rid in robot_ids:
        f = statuses.get(f"agent-{rid}", {}).get("faults") or {}
        dropped += int(f.get("dropped") or 0)
        delayed += int(f.get("delayed") or 0)
    if not dropped and not delayed:
        return ""
    return f"   injected faults: {dropped} peer messages dropped, {delayed} delayed"
