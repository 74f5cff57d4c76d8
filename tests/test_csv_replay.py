"""CsvReplaySource: Nexus `Segments` / Tracker `Objects` exports, and the real fixtures refused."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from fiedler.mocap.csv_replay import CsvReplaySource, load_export, parse_export, yaw_from_helical
from fiedler.mocap.errors import ReplayFormatError

REPO = Path(__file__).resolve().parents[1]


FIXTURES = REPO / "tests" / "fixtures"  # real third-party exports: tests/fixtures/PROVENANCE.md


# Truth: frame, (x_mm, y_mm, yaw_deg) for create1 and create2; None = occluded.
TRUTH = [
    (189, (1000.0, 500.0, 30.0), (-200.0, 0.0, -90.0)),
    (190, (1010.0, 500.0, 31.0), None),
    (191, (1020.0, 501.0, 32.0), (-190.0, 1.0, -89.0)),
]


def nexus_export(delim: str, angle_unit: str, *, layout: str = "Segments",
                 with_trajectories: bool = False, decimal_comma: bool = False) -> str:
    """A file in Nexus's layout: section, rate, names, labels, units, data; CRLF; trailing
    delimiters on the header rows; blank cells for an occluded body."""
    d = delim
    rows: list[str] = []
    if with_trajectories:  # a marker section first, as Nexus writes it, then a blank row
        rows += ["Trajectories" + d * 4, "100" + d * 4, f"{d}{d}create1:m1{d}{d}",
                 f"Frame{d}Sub Frame{d}X{d}Y{d}Z", f"{d}{d}mm{d}mm{d}mm",
                 f"189{d}0{d}1{d}2{d}3", ""]
    if layout == "Segments":
        names = [f"create{i}:create{i}" for i in (1, 2)]
    else:
        names = [f"Global Angle create{i}:create{i}" for i in (1, 2)]
    width = 2 + 12
    rows.append(layout + d * (width - 1))
    rows.append("100" + d * (width - 1))
    rows.append(d * 2 + d.join(n + d * 5 for n in names))
    rows.append(d.join(["Frame", "Sub Frame"] + ["RX", "RY", "RZ", "TX", "TY", "TZ"] * 2))
    rows.append(d * 2 + d.join([angle_unit] * 3 + ["mm"] * 3 + [angle_unit] * 3 + ["mm"] * 3))

    def num(v: float) -> str:
        s = repr(v)
        return s.replace(".", ",") if decimal_comma else s

    for frame, *bodies in TRUTH:
        cells = [str(frame), "0"]
        for b in bodies:
            if b is None:
                cells += [""] * 6
            else:
                x, y, yaw = b
                a = yaw if angle_unit == "deg" else math.radians(yaw)
                cells += [num(0.0), num(0.0), num(a), num(x), num(y), num(95.5)]
        rows.append(d.join(cells) + d)  # trailing delimiter, as in real exports
    return "\r\n".join(rows) + "\r\n"


def check_truth(data_frames: list) -> None:
    assert [f.frame for f in data_frames] == [189, 190, 191]
    assert [f.t_capture for f in data_frames] == pytest.approx([0.0, 0.01, 0.02])
    for f, (_, *bodies) in zip(data_frames, TRUTH, strict=True):
        got = {b.name: b.pose for b in f.bodies}
        for name, truth in zip(("create1", "create2"), bodies, strict=True):
            if truth is None:
                assert got[name] is None
            else:
                p = got[name]
                assert p is not None
                assert (p.x, p.y) == pytest.approx((truth[0] / 1000, truth[1] / 1000))
                assert p.theta == pytest.approx(math.radians(truth[2]))


@pytest.mark.parametrize("delim", [",", ";"])
@pytest.mark.parametrize("unit", ["deg", "rad"])
@pytest.mark.parametrize("layout", ["Segments", "Objects"])
def test_replay_yields_poses_and_times(tmp_path: Path, delim: str, unit: str, layout: str) -> None:
    p = tmp_path / "export.csv"
    p.write_bytes(nexus_export(delim, unit, layout=layout).encode())
    src = CsvReplaySource(p, names=["create1", "create2"], speed=None, rotation="euler_xyz")
    frames = []
    while (f := src.read(0.0)) is not None:
        frames.append(f)
    assert src.exhausted
    check_truth(frames)


def test_rigid_section_is_picked_among_several() -> None:
    data = parse_export(nexus_export(",", "deg", with_trajectories=True), rotation="euler_xyz")
    assert data.section == "Segments" and data.bodies == ("create1", "create2")
    check_truth(list(data.frames))


def test_semicolon_file_with_decimal_commas() -> None:
    data = parse_export(nexus_export(";", "deg", decimal_comma=True), rotation="euler_xyz")
    check_truth(list(data.frames))


def test_unstated_rotation_representation_is_refused_with_advice() -> None:
    with pytest.raises(ReplayFormatError, match="rotation='euler_xyz' or rotation='helical'"):
        parse_export(nexus_export(",", "deg"))


def test_helical_label_is_honoured() -> None:
    text = nexus_export(",", "deg").replace("Segments", "Segments (Helical)", 1)
    data = parse_export(text)
    assert data.rotation == "helical"
    check_truth(list(data.frames))  # rx = ry = 0: helical and Euler headings coincide


def test_helical_heading_of_a_tilted_body() -> None:
    # 90° about x then nothing else: the x-axis stays +x.
    assert yaw_from_helical(math.pi / 2, 0.0, 0.0) == pytest.approx(0.0)
    assert yaw_from_helical(0.0, 0.0, 1.0) == pytest.approx(1.0)


def test_unknown_units_are_refused() -> None:
    with pytest.raises(ReplayFormatError, match="unknown angle unit 'grad'"):
        parse_export(nexus_export(",", "deg").replace("deg", "grad"), rotation="euler_xyz")


def test_missing_subject_is_refused_naming_what_exists() -> None:
    with pytest.raises(ReplayFormatError, match=r"\['create9'\].*create1"):
        parse_export(nexus_export(",", "deg"), names=["create9"], rotation="euler_xyz")


def test_non_numeric_cell_is_refused_with_line_and_column() -> None:
    text = nexus_export(",", "deg").replace("1010.0", "abc")
    with pytest.raises(ReplayFormatError, match=r"line 7, column 6 \(create1:create1 TX\): 'abc'"):
        parse_export(text, rotation="euler_xyz")


def test_decreasing_frames_are_refused() -> None:
    text = nexus_export(",", "deg").replace("\r\n191,", "\r\n188,")
    with pytest.raises(ReplayFormatError, match="does not increase"):
        parse_export(text, rotation="euler_xyz")


def test_not_a_vicon_file_is_refused() -> None:
    with pytest.raises(ReplayFormatError, match="no 'Frame,Sub Frame"):
        parse_export("hello,world\r\n1,2\r\n")


def test_missing_file_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ReplayFormatError, match="no such file"):
        load_export(tmp_path / "nope.csv")


def test_paced_replay_waits_on_the_injected_clock(tmp_path: Path) -> None:
    p = tmp_path / "e.csv"
    p.write_text(nexus_export(",", "deg"))
    now = [0.0]
    waits: list[float] = []

    def sleep(s: float) -> None:
        waits.append(s)
        now[0] += s

    src = CsvReplaySource(p, speed=2.0, rotation="euler_xyz", clock=lambda: now[0], sleep=sleep)
    assert src.read(1.0).frame == 189
    assert src.read(0.001) is None  # due at +0.005 s (0.01 s of file at 2x)
    assert src.read(1.0).frame == 190
    assert now[0] == pytest.approx(0.005)
    assert src.now() == pytest.approx(0.01)


@pytest.mark.parametrize(("name", "found"), [
    ("vicon_nexus_trajectories_pyomeca_markers_first200.csv",
     r"section 'Trajectories' .*100 Hz, 51 marker X/Y/Z groups: a marker-only export"),
    ("vicon_nexus_devices_pyomeca_analogs_first200.csv",
     r"section 'Devices' .*2000 Hz, 38 analog device channels in V"),
])
def test_real_nexus_fixtures_are_refused_with_what_was_found(name: str, found: str) -> None:
    with pytest.raises(ReplayFormatError, match=r"no rigid-body section.*" + found):
        CsvReplaySource(FIXTURES / name, speed=None)


def test_sub_frame_rows_and_a_cut_off_last_row() -> None:
    text = nexus_export(",", "deg")
    text = text.replace("\r\n190,0,", "\r\n189,1,0,0,0,0,0,0\r\n190,0,", 1)  # device-rate row
    text = text.rstrip("\r\n")
    text = text[: text.rfind(",-190.0")] + "\r\n"  # last row cut inside create2's columns
    data = parse_export(text, rotation="euler_xyz")
    assert data.skipped_sub_frames == 1
    assert [f.frame for f in data.frames] == [189, 190, 191]
    last = {b.name: b.pose for b in data.frames[-1].bodies}
    assert last["create1"] is not None and last["create2"] is None
