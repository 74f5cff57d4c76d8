"""The MCAP log's layout: channels, schemas, metadata records, conventions and provenance.

The layout is the contract in docs/architecture.md ("MCAP log layout") and is documented field by
field in docs/log_format.md. In short: one JSON message per channel and frame, JSON Schemas with
Foxglove's well-known names for poses, transforms and the scene, and `fiedler.*` schemas for the
rest. Times: `log_time` = `publish_time` = experiment time in integer nanoseconds, t = 0 at frame
0. Lengths are metres, angles radians (a heading is a yaw quaternion), speeds m/s and rad/s.
`agent/log/writer.py` writes it and `agent/log/reader.py` reads it; both take their names from
here.
"""

from __future__ import annotations

import contextlib
import functools
import gc
import json
import math
import platform
import re
import socket
import subprocess
import time
from collections.abc import Iterator, Mapping
from datetime import UTC, datetime
from importlib import metadata as importlib_metadata
from importlib import resources
from pathlib import Path
from typing import Any

LOG_FORMAT_VERSION = "1"
"""Version of the layout in docs/log_format.md; stored in the `experiment` metadata record."""

METADATA_NAME = "experiment"
END_METADATA_NAME = "experiment_end"
"""Metadata record written by `close()`: wall-clock time the log was finished."""
TIME_ZERO_METADATA_NAME = "time_zero"
"""Metadata record `LogWriter.time_zero` writes: the wall clock of t = 0 (runs)."""
COMPLETENESS_NAME = "completeness"
"""Metadata record the recorder writes at close: what arrived of every published stream."""
WORLD_FRAME = "world"

GRAPH_PERIOD_S = 0.1
"""[s of experiment time] the communication graph on `/scene/graph` is drawn at most this often
(10 Hz is smooth in Foxglove and keeps it a small share of the file)."""

LOG_LEVEL_INFO = 2
LOG_LEVELS = {"debug": 1, "warning": 3, "estop": 3, "leave": 3, "error": 4, "collision": 4}
"""foxglove.Log level per event kind (1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL); any other
kind is INFO."""

NS_PER_S = 1_000_000_000

ROBOT_TOPIC = re.compile(r"/robots/(\d+)/(pose|true_pose|estimator|command|diagnostics)")
"""Per-robot channels: `/robots/<id>/<kind>`."""
STATUS_TOPIC = re.compile(r"/processes/(.+)/status")
"""Status of a runtime process: `/processes/<process>/status`."""

# --------------------------------------------------------------------------------------------
# Provenance: the `experiment` metadata record's when, where and which code


def fiedler_version() -> str:
    """The installed fiedler's version ("unknown" when not installed)."""
    try:
        return importlib_metadata.version("fiedler")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


def wall_clock(prefix: str) -> dict[str, str]:
    """Now, as `<prefix>_time_utc` (ISO 8601, Z) and `<prefix>_time_unix_ns`."""
    now_ns = time.time_ns()
    stamp = datetime.fromtimestamp(now_ns / 1e9, tz=UTC).isoformat(timespec="microseconds")
    return {
        f"{prefix}_time_utc": stamp.replace("+00:00", "Z"),
        f"{prefix}_time_unix_ns": str(now_ns),
    }


@functools.cache
def _git_revision() -> tuple[str, str]:
    """(commit, dirty) of the git checkout this module runs from, or ("unknown", "unknown").

    Only a checkout whose `agent/log/layout.py` is this very file counts (an installed copy
    inside some other repository must not report that repository). Never raises.
    """
    here = Path(__file__).resolve()

    def git(*args: str) -> str | None:
        try:
            out = subprocess.run(
                ["git", "-C", str(here.parent), *args],
                capture_output=True,
                text=True,
                timeout=5.0,
                check=False,
            )
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout.strip() if out.returncode == 0 else None

    top = git("rev-parse", "--show-toplevel")
    if not top or Path(top, "agent", "log", here.name).resolve() != here:
        return "unknown", "unknown"
    rev = git("rev-parse", "HEAD")
    if not rev:
        return "unknown", "unknown"
    status = git("status", "--porcelain", "--untracked-files=no")
    return rev, "unknown" if status is None else ("true" if status else "false")


def provenance() -> dict[str, str]:
    """Where and when a log is written, for lining it up with video or a VICON capture:
    wall-clock start (UTC ISO 8601 and Unix ns), host, fiedler version, git revision and
    whether the checkout had uncommitted changes ("unknown" without git), Python version."""
    rev, dirty = _git_revision()
    return {
        **wall_clock("start"),
        "host": socket.gethostname(),
        "fiedler_version": fiedler_version(),
        "git_revision": rev,
        "git_dirty": dirty,
        "python_version": platform.python_version(),
    }


# --------------------------------------------------------------------------------------------
# Orientation: a heading θ is the yaw quaternion (0, 0, sin θ/2, cos θ/2)


def yaw_quaternion(theta: float) -> dict[str, float]:
    half = 0.5 * float(theta)
    return {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)}


def quaternion_yaw(q: Mapping[str, Any]) -> float:
    """Yaw [rad, (−π, π]] of a quaternion; NaN if a component is missing (null)."""
    try:
        x, y, z, w = (float(q[k]) for k in ("x", "y", "z", "w"))
    except (KeyError, TypeError):
        return math.nan
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


# --------------------------------------------------------------------------------------------
# JSON Schemas. The foxglove.* schemas are Foxglove's official ones, vendored unmodified from
# @foxglove/schemas (agent/log/foxglove_schemas/PROVENANCE.md) and registered as they are, so what
# we write can be checked against what Foxglove defines. The fiedler.* schemas are our own; they
# use "null" alongside "number" because NaN/inf are written as null.

FOXGLOVE_SCHEMAS = ("PoseInFrame", "FrameTransforms", "SceneUpdate", "Log")
"""Foxglove well-known types this log uses; `foxglove.<name>` is the schema name Foxglove
recognises (schema encoding jsonschema, message encoding json)."""


@functools.cache
def _foxglove_schema_text(name: str) -> str:
    if name not in FOXGLOVE_SCHEMAS:
        raise KeyError(f"no vendored Foxglove schema {name!r}; have {FOXGLOVE_SCHEMAS}")
    path = resources.files("fiedler.agent.log").joinpath(f"foxglove_schemas/{name}.json")
    return path.read_text(encoding="utf-8")


def foxglove_schema(name: str) -> dict[str, Any]:
    """Foxglove's official JSON Schema of `foxglove.<name>` (vendored @foxglove/schemas 2.1.0),
    a fresh dict on every call."""
    schema: dict[str, Any] = json.loads(_foxglove_schema_text(name))
    return schema


def json_schemas() -> dict[str, dict[str, Any]]:
    """Every schema of the log by name (SCHEMA_NAMES): Foxglove's, then fiedler's own."""
    nnum = {"type": ["number", "null"]}

    def own(title: str, description: str, props: dict[str, Any], **extra: Any) -> dict[str, Any]:
        return {
            "title": title,
            "description": description,
            "type": "object",
            "properties": props,
            **extra,
        }

    estimator = own(
        "fiedler.EstimatorState",
        "λ2 estimator state of one robot: kind yang [y, z1, z2, w1, w2]; kind power the same "
        "five slots hold y(r), (Ly)(r-1), the epoch's max exponent and max degree, and the "
        "phase (docs/estimators.md); its λ2 estimate and whether the robot has been released.",
        {
            "y": nnum,
            "z1": nnum,
            "z2": nnum,
            "w1": nnum,
            "w2": nnum,
            "lambda2_hat": nnum,
            "released": {"type": "boolean"},
        },
    )
    command = own(
        "fiedler.Command",
        "Unicycle command of one robot after saturation: v [m/s], omega [rad/s].",
        {"v": nnum, "omega": nnum},
    )
    diagnostics = own(
        "fiedler.Diagnostics",
        "Per-tick diagnostics of one robot (fields of agent.tick.Diagnostics); vectors are "
        "[x, y] lists in m/s; NaN/inf are written as null.",
        {
            "lambda2_hat": nnum,
            "beta2": nnum,
            "n_neighbors": {"type": "integer"},
            "released": {"type": "boolean"},
            "e_theta": nnum,
            "v": nnum,
            "omega": nnum,
            "tau_c": {"type": "array", "items": nnum},
            "tau_f": {"type": "array", "items": nnum},
            "tau_a": {"type": "array", "items": nnum},
            "tau": {"type": "array", "items": nnum},
        },
        additionalProperties=True,
    )
    fleet = own(
        "fiedler.FleetConnectivity",
        "Ground-truth connectivity of the whole fleet from all poses: lambda2 of the Laplacian, "
        "det M, minimum pairwise distance d_min [m] and the robot ids of that pair.",
        {
            "lambda2": nnum,
            "det_m": nnum,
            "d_min": nnum,
            "d_min_pair": {"type": ["array", "null"], "items": {"type": "integer"}},
        },
    )
    status = own(
        "fiedler.ProcessStatus",
        "Status of one runtime process (free-form fields besides `process`).",
        {"process": {"type": "string"}},
        additionalProperties=True,
    )
    own_schemas = {
        s["title"]: s
        for s in (
            estimator,
            command,
            diagnostics,
            fleet,
            status,
        )
    }
    return {**{f"foxglove.{n}": foxglove_schema(n) for n in FOXGLOVE_SCHEMAS}, **own_schemas}


SCHEMA_NAMES = (
    "foxglove.PoseInFrame",
    "foxglove.FrameTransforms",
    "foxglove.SceneUpdate",
    "foxglove.Log",
    "fiedler.EstimatorState",
    "fiedler.Command",
    "fiedler.Diagnostics",
    "fiedler.FleetConnectivity",
    "fiedler.ProcessStatus",
)


@contextlib.contextmanager
def gc_paused() -> Iterator[None]:
    """The cyclic collector off while a log is decoded or a block of ticks encoded: a million
    short-lived dicts, lists and strings, with no cycles among them, set off a collection every
    few thousand messages, which was a third of read_log's time."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()
