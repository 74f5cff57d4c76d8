"""open_source kinds and the optional DataStream source (with a fake motioncapture module)."""

from __future__ import annotations

import threading
import types
from pathlib import Path

import pytest
from fiedler.agent.config import parse_config
from fiedler.mocap.datastream_source import DataStreamSource, yaw_from_quaternion
from fiedler.mocap.errors import MocapConnectError, MocapSourceError
from fiedler.mocap.sources import open_source
from fiedler.mocap.udp_source import ViconUdpSource

CFG = parse_config({"name": "t", "robots": [{"id": 1, "start": {"x": 0, "y": 0}},
                                            {"id": 2, "start": {"x": 1, "y": 0}}],
                    "mocap": {"source": "vicon-udp", "vicon_udp": {"host": "127.0.0.1"}}})


def test_vicon_udp_kind_uses_the_yaml_section_and_overrides() -> None:
    src = open_source("vicon-udp", config=CFG, port=0)
    try:
        assert isinstance(src, ViconUdpSource) and src.address[0] == "127.0.0.1"
    finally:
        src.close()


@pytest.mark.parametrize(("kind", "match"), [("sim", "provided by the runtime"),
                                             ("optitrack", "unknown mocap source kind")])
def test_unknown_kinds_are_refused_clearly(kind: str, match: str) -> None:
    with pytest.raises(MocapSourceError, match=match):
        open_source(kind, config=CFG)


def test_bad_options_and_missing_path_are_refused() -> None:
    with pytest.raises(MocapSourceError, match="bad options"):
        open_source("vicon-udp", config=CFG, prot=1)
    with pytest.raises(MocapSourceError, match="needs path"):
        open_source("replay", config=CFG)


def test_replay_kind_opens_a_csv(tmp_path: Path) -> None:
    p = tmp_path / "e.csv"
    p.write_text("Segments\n100\n,,create1:create1,,,,,,,,,,,\n"
                 "Frame,Sub Frame,RX,RY,RZ,TX,TY,TZ,RX,RY,RZ,TX,TY,TZ\n"
                 ",,rad,rad,rad,mm,mm,mm,rad,rad,rad,mm,mm,mm\n"
                 "1,0,0,0,0.5,100,200,0,,,,,,\n".replace("create1:create1,,,,,,",
                                                          "create1:create1,,,,,,create2:create2"))
    src = open_source("replay", config=CFG, path=p, speed=None, rotation="euler_xyz")
    f = src.read(0.0)
    assert f is not None
    poses = {b.name: b.pose for b in f.bodies}
    assert poses["create2"] is None and poses["create1"].x == pytest.approx(0.1)


class _Quat:
    def __init__(self, w: float, x: float, y: float, z: float) -> None:
        self.w, self.x, self.y, self.z = w, x, y, z


def _fake_module(connect_blocks: bool) -> types.ModuleType:
    mod = types.ModuleType("motioncapture")
    never = threading.Event()

    class Mc:
        def __init__(self) -> None:
            self.n = 0
            self.rigidBodies: dict[str, object] = {}

        def waitForNextFrame(self) -> None:
            self.n += 1
            if self.n > 1:
                never.wait(5.0)  # one frame only, then block like an idle server
            rb = types.SimpleNamespace(position=(1.0, 2.0, 0.1), rotation=_Quat(0.0, 0.0, 0.0, 1.0))
            self.rigidBodies = {"create1": rb}

    def connect(kind: str, opts: dict) -> Mc:
        if connect_blocks:
            never.wait(5.0)
        return Mc()

    mod.connect = connect  # type: ignore[attr-defined]
    return mod


def test_datastream_source_reads_frames_and_marks_missing_bodies_occluded() -> None:
    src = DataStreamSource("vicon", names=["create1", "create2"], module=_fake_module(False))
    try:
        f = src.read(5.0)
    finally:
        src.close()
    assert f is not None
    poses = {b.name: b.pose for b in f.bodies}
    assert poses["create2"] is None
    assert (poses["create1"].x, poses["create1"].y) == (1.0, 2.0)
    assert poses["create1"].theta == pytest.approx(3.141592653589793)


def test_datastream_connect_that_hangs_times_out_with_a_clear_error() -> None:
    with pytest.raises(MocapConnectError, match="no Vicon DataStream server answered"):
        DataStreamSource("10.255.255.1", connect_timeout_s=0.2, module=_fake_module(True))


def test_quaternion_heading() -> None:
    assert yaw_from_quaternion(1.0, 0.0, 0.0, 0.0) == 0.0
    s = 0.5 ** 0.5
    assert yaw_from_quaternion(s, 0.0, 0.0, s) == pytest.approx(3.141592653589793 / 2)
