"""The writer's hand-written JSON encoders write exactly what the general JSON path writes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from fiedler.agent.core.tick import Diagnostics
from fiedler.agent.log.layout import yaw_quaternion
from fiedler.agent.log.writer import LogWriter, _dumps
from mcap.reader import make_reader
from test_recording import small_config

ODD = [0.0, -0.0, 1.0, -2.5, 1e-300, 1.7976931348623157e308, 0.1 + 0.2, math.nan, math.inf,
       -math.inf, 3]


def messages(path: Path) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    with path.open("rb") as f:
        for _, ch, m in make_reader(f).iter_messages(log_time_order=False):
            out.setdefault(ch.topic, []).append(m.data)
    return out


@pytest.mark.parametrize("v", ODD)
def test_fast_encoders_match_the_general_json_path(tmp_path: Path, v: float) -> None:
    path = tmp_path / "enc.mcap"
    diag = Diagnostics(lambda2_hat=v, lambda2_used=1.0, beta2=np.float64(v), n_neighbors=2,
                       released=True, pose_ok=False, tau_c=(v, 0.5), tau_f=(0.0, v),
                       tau_a=(np.float64(1.0), 2.0), tau=(v, v), e_theta=v, v=0.1, omega=v,
                       estimator_reset=False)
    t, th = 1.25, float(v) if math.isfinite(v) else 0.3
    with LogWriter(path, small_config(), source="simulate") as w:
        w.pose(t, 1, v, 2.0, th)
        w.pose(t, 1, 1.0, v, th, truth=True)
        w.estimator(t, 1, [v, 0.2, v, 0.4, np.float64(0.5)], v, False)
        w.command(t, 1, v, -v)
        w.diagnostics(t, 1, diag)
        w.fleet(t, v, 2.0, v, (1, 2))
        w.fleet(t, v, 2.0, v, None)
    got = messages(path)
    v = float(v)  # the channel methods take numbers as floats
    ns = 1_250_000_000
    stamp = {"sec": 1, "nsec": 250_000_000}
    q = yaw_quaternion(th)

    def pose(x: float, y: float) -> dict[str, object]:
        return {"timestamp": stamp, "frame_id": "world",
                "pose": {"position": {"x": x, "y": y, "z": 0.0}, "orientation": q}}

    assert got["/robots/1/pose"] == [_dumps(pose(v, 2.0))]
    assert got["/robots/1/true_pose"] == [_dumps(pose(1.0, v))]
    tf = {"transforms": [{"timestamp": stamp, "parent_frame_id": "world",
                          "child_frame_id": "robot_1", "translation": {"x": v, "y": 2.0, "z": 0.0},
                          "rotation": q}]}
    assert got["/tf"] == [_dumps(tf)]
    est = {"y": v, "z1": 0.2, "z2": v, "w1": 0.4, "w2": 0.5, "lambda2_hat": v, "released": False}
    assert got["/robots/1/estimator"] == [_dumps(est)]
    assert got["/robots/1/command"] == [_dumps({"v": v, "omega": -v})]
    assert got["/robots/1/diagnostics"] == [_dumps(diag)]
    assert got["/fleet/connectivity"] == [
        _dumps({"lambda2": v, "det_m": 2.0, "d_min": v, "d_min_pair": [1, 2]}),
        _dumps({"lambda2": v, "det_m": 2.0, "d_min": v, "d_min_pair": None}),
    ]
    for data in got["/robots/1/diagnostics"] + got["/robots/1/pose"]:
        json.loads(data)  # valid JSON: no NaN/Infinity tokens
    assert ns == 1_250_000_000
