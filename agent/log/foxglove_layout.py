"""A Foxglove layout for fiedler logs and live runs: `fiedler layout` writes it as JSON.

The file is what Foxglove (app.foxglove.dev, desktop) and Lichtblick import with "Layouts →
Import from file": `configById` (one config per panel, keyed `<panel type>!<name>`),
`globalVariables`, `userNodes`, `linkedGlobalVariables`, `playbackConfig` and `layout`, a
react-mosaic tree of `{first, second, direction, splitPercentage}` whose leaves are those keys.
Panel types and config fields are the apps' own (Lichtblick's panels/ThreeDeeRender, Plot and
Log sources, which both apps share): the Log panel's type is still called "RosOut".

Every topic and field named here is one that agent/log/writer.py writes (docs/log_format.md);
tests/test_foxglove_layout.py checks each against a simulated MCAP, so a renamed channel or
field fails there rather than as an empty panel in the lab. The layout names no topic that a
hardware run lacks (`/robots/<id>/true_pose` exists only in the simulator and on loopback).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from fiedler.agent.log.layout import WORLD_FRAME

if TYPE_CHECKING:
    from fiedler.agent.config import ExperimentConfig

SCENE_TOPIC = "/scene"
GRAPH_TOPIC = "/scene/graph"
FLEET_TOPIC = "/fleet/connectivity"
EVENTS_TOPIC = "/events"
LAMBDA2_FIELD = "lambda2"
D_MIN_FIELD = "d_min"
LAMBDA2_HAT_FIELD = "lambda2_hat"
V_FIELD = "v"
OMEGA_FIELD = "omega"

PANEL_3D = "3D!fleet"
PANEL_LAMBDA2 = "Plot!lambda2"
PANEL_D_MIN = "Plot!d_min"
PANEL_V = "Plot!v"
PANEL_OMEGA = "Plot!omega"
PANEL_EVENTS = "RosOut!events"

# Foxglove reads its own key for a panel's title and Lichtblick another; each ignores the other's.
_TITLE_KEYS = ("foxglovePanelTitle", "lichtblickPanelTitle")

# Robot colours avoid the reds and orange that mark the fleet truth and the limits, so a robot's
# estimate never reads as a threshold; the same colour is its arrow in the 3D panel.
ROBOT_COLORS = ("#1f77b4", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22",
                "#7f7f7f", "#aec7e8", "#98df8a", "#c5b0d5", "#c49c94")
TRUTH_COLOR = "#ff7f0e"
LIMIT_COLOR = "#d62728"
OUTER_COLOR = "#ff9896"

GRID_STEP_M = 0.5
_VIEW_MARGIN_M = 0.3  # beyond the avoidance circle of the outermost robot


def robot_topic(robot_id: int, kind: str) -> str:
    """`/robots/<id>/<kind>`, the per-robot channels of docs/log_format.md."""
    return f"/robots/{int(robot_id)}/{kind}"


def robot_color(index: int) -> str:
    return ROBOT_COLORS[index % len(ROBOT_COLORS)]


def _number(x: float) -> str:
    """A constant as a Plot path: both apps draw a numeric path as a horizontal reference line."""
    return format(float(x), ".10g")


def _series(value: str, label: str, color: str, line_size: float | None = None) -> dict[str, Any]:
    # receiveTime is the MCAP log time, which is experiment time (also in the live view), and
    # the fiedler.* messages carry no header stamp to use instead.
    path: dict[str, Any] = {"value": value, "enabled": True, "timestampMethod": "receiveTime",
                            "label": label, "color": color}
    if line_size is not None:
        path["lineSize"] = line_size
    return path


def _reference(value: float, label: str, color: str = LIMIT_COLOR) -> dict[str, Any]:
    return _series(_number(value), label, color)


def _plot(title: str, paths: list[dict[str, Any]], min_y: float | None = None) -> dict[str, Any]:
    config: dict[str, Any] = {key: title for key in _TITLE_KEYS}
    config.update({
        "paths": paths,
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "showLegend": True,
        "legendDisplay": "floating",
        "showPlotValuesInLegend": True,
        "isSynced": True,  # one time axis for every plot: zoom one, zoom all
        "xAxisVal": "timestamp",
        "sidebarDimension": 240,
    })
    if min_y is not None:
        config["minYValue"] = min_y
    return config


def _three_d(ids: Sequence[int], arena: tuple[float, float, float, float] | None,
             margin_m: float) -> dict[str, Any]:
    """The 3D panel: top-down orthographic view of the world frame, the arena in sight."""
    x0, x1, y0, y1 = arena if arena is not None else (-1.0, 1.0, -1.0, 1.0)
    view_m = max(x1 - x0, y1 - y0) + 2.0 * margin_m  # the view's height, in metres
    reach = max(abs(x0), abs(x1), abs(y0), abs(y1)) + margin_m + 1.0  # beyond the view
    grid_m = 2.0 * GRID_STEP_M * math.ceil(reach / GRID_STEP_M)
    topics: dict[str, dict[str, Any]] = {
        # robot_<id> entities (r and R circles, id) are frame-locked to each robot's /tf frame
        SCENE_TOPIC: {"visible": True, "showOutlines": True},
        GRAPH_TOPIC: {"visible": True, "showOutlines": False},
    }
    for k, rid in enumerate(ids):
        topics[robot_topic(rid, "pose")] = {
            "visible": True, "type": "arrow", "arrowScale": [0.3, 0.05, 0.05],
            "color": robot_color(k),
        }
    config: dict[str, Any] = {key: "Fleet: poses, r/R circles, communication graph"
                              for key in _TITLE_KEYS}
    config.update({
        # Orthographic with phi 0 looks straight down with +x right and +y up, and `distance`
        # is then the height of the view in metres.
        "cameraState": {
            "perspective": False, "distance": round(view_m, 3), "phi": 0.0, "thetaOffset": 0.0,
            "targetOffset": [round(0.5 * (x0 + x1), 3), round(0.5 * (y0 + y1), 3), 0.0],
            "target": [0.0, 0.0, 0.0], "targetOrientation": [0.0, 0.0, 0.0, 1.0],
            "fovy": 45.0, "near": 0.01, "far": 5000.0,
        },
        "followTf": WORLD_FRAME,
        "followMode": "follow-pose",
        # /tf needs no entry: the panel always subscribes to every transform topic. Its frame
        # axes stay small and unlabelled; the scene already labels each robot with its id.
        "scene": {"transforms": {"showLabel": False, "axisScale": 0.15, "enablePreloading": True}},
        "transforms": {},
        "topics": topics,
        "layers": {
            "grid": {
                "visible": True, "frameLocked": True, "label": f"Grid ({GRID_STEP_M:g} m)",
                "instanceId": "grid", "layerId": "foxglove.Grid", "frameId": WORLD_FRAME,
                "size": grid_m, "divisions": round(grid_m / GRID_STEP_M), "lineWidth": 1,
                "color": "#248eff", "position": [0.0, 0.0, 0.0], "rotation": [0.0, 0.0, 0.0],
                "order": 1,
            },
        },
    })
    return config


def foxglove_layout(
    robot_ids: Sequence[int],
    *,
    r: float | None = None,
    R: float | None = None,
    alpha_bar: float | None = None,
    v_max: float | None = None,
    omega_max: float | None = None,
    arena: tuple[float, float, float, float] | None = None,
) -> dict[str, Any]:
    """The layout for a fleet of `robot_ids`, as the JSON-able dict Foxglove imports.

    Panels: the 3D view of `world` (poses, /tf frames, r and R circles, goals, graph); λ2 of
    the fleet against every robot's λ̂2 (and ᾱ); d_min (and r, R); every robot's v (±v_max)
    and ω (±ω_max); the events. A limit left None draws no reference line. `arena` is
    (x_min, x_max, y_min, y_max) [m] of what the 3D view must show (default ±1 m).
    """
    ids = [int(i) for i in robot_ids]
    if not ids:
        raise ValueError("a layout needs at least one robot id")
    if len(set(ids)) != len(ids) or min(ids) < 1:
        raise ValueError(f"robot ids must be distinct and >= 1, got {ids}")
    margin = (R if R is not None else 0.0) + _VIEW_MARGIN_M

    lam = [_series(f"{FLEET_TOPIC}.{LAMBDA2_FIELD}", "λ2 (fleet, true)", TRUTH_COLOR, 3.0)]
    lam += [_series(f"{robot_topic(rid, 'estimator')}.{LAMBDA2_HAT_FIELD}", f"λ̂2 robot {rid}",
                    robot_color(k)) for k, rid in enumerate(ids)]
    if alpha_bar is not None:
        lam.append(_reference(alpha_bar, f"ᾱ = {alpha_bar:g}"))
    d_min = [_series(f"{FLEET_TOPIC}.{D_MIN_FIELD}", "d_min (closest pair)", TRUTH_COLOR, 2.0)]
    if r is not None:
        d_min.append(_reference(r, f"r = {r:g} m"))
    if R is not None:
        d_min.append(_reference(R, f"R = {R:g} m", OUTER_COLOR))

    def per_robot(field: str, symbol: str, limit: float | None, unit: str) -> list[dict[str, Any]]:
        paths = [_series(f"{robot_topic(rid, 'command')}.{field}", f"{symbol} robot {rid}",
                         robot_color(k)) for k, rid in enumerate(ids)]
        if limit is not None:
            paths += [_reference(limit, f"+{symbol}_max = {limit:g} {unit}"),
                      _reference(-limit, f"-{symbol}_max", OUTER_COLOR)]
        return paths

    title_events = {key: "Events (/events)" for key in _TITLE_KEYS}
    config_by_id: dict[str, Any] = {
        PANEL_3D: _three_d(ids, arena, margin),
        PANEL_LAMBDA2: _plot("λ2 (true) against λ̂2 (each robot's estimate)", lam, 0.0),
        PANEL_D_MIN: _plot("d_min [m]: minimum pairwise distance", d_min, 0.0),
        PANEL_V: _plot("v [m/s]: commanded speed", per_robot(V_FIELD, "v", v_max, "m/s")),
        PANEL_OMEGA: _plot("ω [rad/s]: commanded turn rate",
                           per_robot(OMEGA_FIELD, "ω", omega_max, "rad/s")),
        PANEL_EVENTS: {**title_events, "searchTerms": [], "minLogLevel": 1,
                       "topicToRender": EVENTS_TOPIC},
    }
    layout = {
        "direction": "row",
        "splitPercentage": 50,
        "first": {"direction": "column", "splitPercentage": 72,
                  "first": PANEL_3D, "second": PANEL_EVENTS},
        "second": {
            "direction": "column",
            "splitPercentage": 50,
            "first": {"direction": "column", "splitPercentage": 50,
                      "first": PANEL_LAMBDA2, "second": PANEL_D_MIN},
            "second": {"direction": "column", "splitPercentage": 50,
                       "first": PANEL_V, "second": PANEL_OMEGA},
        },
    }
    return {
        "configById": config_by_id,
        "globalVariables": {},
        "userNodes": {},
        "linkedGlobalVariables": [],
        "playbackConfig": {"speed": 1.0},
        "layout": layout,
    }


def config_layout(cfg: ExperimentConfig) -> dict[str, Any]:
    """foxglove_layout for an experiment: its robots, r, R, ᾱ, v_max, ω_max, and an arena
    that holds every start and goal."""
    xs = [p for rb in cfg.robots for p in (rb.start.x, *(rb.goal[:1] if rb.goal else ()))]
    ys = [p for rb in cfg.robots for p in (rb.start.y, *(rb.goal[1:] if rb.goal else ()))]
    c = cfg.control
    return foxglove_layout(
        cfg.robot_ids, r=c.r, R=c.R, alpha_bar=c.alpha_bar, v_max=cfg.limits.v_max,
        omega_max=cfg.limits.omega_max, arena=(min(xs), max(xs), min(ys), max(ys)),
    )
