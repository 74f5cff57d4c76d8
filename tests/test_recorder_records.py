"""The recorder logs each record once, late or not (issue 18: what the lab sees is true).

zenoh-ext hands a recovered sample over after newer ones; the stream accounting counts it as
recorded, so the log must hold it too. Lockstep stall recovery re-sends records: those the log
holds already are not logged twice.
"""

from __future__ import annotations

import threading
from pathlib import Path

from fiedler.agent.config import load_config
from fiedler.agent.log.reader import read_log
from fiedler.agent.log.writer import LogWriter
from fiedler.agent.net import wire
from fiedler.agent.runtime import recorder as rec_mod

CONFIGS = Path(__file__).resolve().parent / "configs"


def test_a_late_mocap_frame_is_logged_and_a_resent_one_is_not(tmp_path: Path) -> None:
    cfg = load_config(CONFIGS / "runtime_three.yaml")
    rec = rec_mod.Recorder(None, wire.KeySpace("t"), cfg, tmp_path / "r.mcap",  # type: ignore[arg-type]
                           stop=threading.Event(), lockstep=True)
    frames = [0, 1, 3, 2, 3, 4, 2]  # 2 comes late (after 3); the second 3 and 2 are re-sends
    with LogWriter(tmp_path / "r.mcap", cfg, source="run") as w:
        for f in frames:
            for rid in cfg.robot_ids:
                rec._write_record(w, wire.MocapPose(rid, f, f * cfg.dt, f * cfg.dt,
                                                    0.1 * f, float(rid), 0.0))
    log = read_log(tmp_path / "r.mcap")
    for rid in cfg.robot_ids:
        pose = log.robots[rid].pose
        assert sorted(round(t / cfg.dt) for t in pose.t) == [0, 1, 2, 3, 4], pose.t
    assert rec.counts.get("duplicate") == 2 * len(cfg.robot_ids)
