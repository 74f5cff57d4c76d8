"""CsvReplaySource: replay a Vicon Nexus / Tracker CSV rigid-body export as a PoseSource.

Format source: docs/vicon.md#csv-exports (PaulT95/Import_Vicon_Data on sections,
AG6GR/Vicon_CSV for Tracker's "Global Angle <object>" layout, the Nexus `Segments` header
`Frame,Sub Frame,RX,RY,RZ,TX,TY,TZ`). Each section of the file has a 5-row header:

    row 1  section name          Segments | Objects | Trajectories | Devices | Model Outputs
    row 2  sample rate [Hz]      100
    row 3  names                 ,,Subject:Segment,,,,,   (over the first column of each group)
    row 4  axis labels           Frame,Sub Frame,RX,RY,RZ,TX,TY,TZ,...
    row 5  units                 ,,deg,deg,deg,mm,mm,mm,...
    row 6+ data                  blank cells = occluded; sections end at a blank row

What is handled: `,` or `;` delimiter (sniffed from the `Frame` row; with `;` a decimal comma
is accepted), CRLF, a UTF-8 BOM, trailing delimiters, short rows (missing cells = blank),
several sections (the rigid-body one, i.e. with RX,RY,RZ,TX,TY,TZ groups, is used), units
mm/cm/m and deg/rad from the units row, Sub Frame ≠ 0 rows skipped (device-rate rows).
Times: t = (Frame − Frame₀)/rate [s], so t = 0 at the first data row.

What is refused (ReplayFormatError, naming what was found): marker-only `Trajectories` exports,
`Devices` exports, anything without RX..TZ groups, unknown units, non-numeric cells, frame
numbers that do not increase, and RX,RY,RZ whose meaning (Euler XYZ or helical) is not stated:
the exporter setting is not written in standard files, so unless a label says "helical" or
"euler", the caller must pass rotation="euler_xyz" or rotation="helical".
"""

from __future__ import annotations

import csv
import logging
import math
import re
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from fiedler.agent.core.state import Pose2D
from fiedler.agent.interfaces import BodySample, MocapFrame
from fiedler.mocap.errors import DegenerateHeading, ReplayFormatError
from fiedler.mocap.vicon_datagram import yaw_from_euler_xyz

log = logging.getLogger(__name__)

Rotation = Literal["auto", "euler_xyz", "helical"]
RIGID_LABELS = ("RX", "RY", "RZ", "TX", "TY", "TZ")
LENGTH_TO_M = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}
ANGLE_TO_RAD = {"deg": math.pi / 180.0, "degrees": math.pi / 180.0, "°": math.pi / 180.0,
                "rad": 1.0, "radians": 1.0}
_FRAME_ROW = re.compile(r"^\s*\"?Frame\"?\s*([,;\t])")
_NUMBER = re.compile(r"^\s*[-+]?\d")
_TRACKER_PREFIX = re.compile(r"^\s*global\s+angle\s+", re.IGNORECASE)


def yaw_from_helical(hx: float, hy: float, hz: float, *, min_horizontal: float = 1e-6) -> float:
    """Heading [rad] of the body x-axis for a helical (axis × angle, rad) rotation vector.

    Rodrigues: R = I + sinθ·K + (1 − cosθ)·K², θ = |h|, k = h/θ; the x-axis is R's first column
    (1 − (1−c)(ky² + kz²), s·kz + (1−c)·kx·ky, ...). Equal to hz when hx = hy = 0.
    """
    theta = math.sqrt(hx * hx + hy * hy + hz * hz)
    if theta < 1e-15:
        return 0.0
    kx, ky, kz = hx / theta, hy / theta, hz / theta
    s, c1 = math.sin(theta), 1.0 - math.cos(theta)
    ex = 1.0 - c1 * (ky * ky + kz * kz)
    ey = s * kz + c1 * kx * ky
    if math.hypot(ex, ey) < min_horizontal:
        raise DegenerateHeading(f"body x-axis is vertical (helical {hx}, {hy}, {hz})",
                                (hx, hy, hz))
    return math.atan2(ey, ex)


@dataclass(frozen=True, slots=True)
class _Group:
    """One rigid body's six columns inside a section."""

    label: str  # cleaned name-row label, e.g. "create1:create1"
    columns: dict[str, int]  # RX..TZ -> column index
    length_scale: float  # -> m
    angle_scale: float  # -> rad


@dataclass(frozen=True, slots=True)
class _Section:
    name: str
    line: int  # 1-based line of the section name
    rate_hz: float | None
    names_row: list[str]
    labels: list[str]
    units: list[str]
    data: list[tuple[int, list[str]]]  # (1-based line, cells)


def _sniff_delimiter(lines: Sequence[str], source: str) -> str:
    for line in lines:
        m = _FRAME_ROW.match(line)
        if m:
            return m.group(1)
    first = lines[0][:60] if lines else ""
    raise ReplayFormatError(
        f"{source}: no 'Frame,Sub Frame,...' header row found; this is not a Nexus/Tracker CSV "
        f"export (first line: {first!r})")


def _split_sections(rows: list[list[str]], source: str) -> list[_Section]:
    sections: list[_Section] = []
    for i, row in enumerate(rows):
        if not row or row[0].strip().strip('"') != "Frame":
            continue
        if i < 3:
            raise ReplayFormatError(f"{source}: 'Frame' row at line {i + 1} lacks the section "
                                    "name, rate and names rows above it")
        name = rows[i - 3][0].strip() if rows[i - 3] else ""
        rate_cell = rows[i - 2][0].strip() if rows[i - 2] else ""
        try:
            rate: float | None = float(rate_cell)
        except ValueError:
            rate = None
        data: list[tuple[int, list[str]]] = []
        for j in range(i + 2, len(rows)):
            cells = rows[j]
            if not any(c.strip() for c in cells):
                break  # a blank row ends the section (Nexus separates sections so)
            if not _NUMBER.match(cells[0]):
                break  # the next section's name row, when no blank row came first
            data.append((j + 1, cells))
        units = rows[i + 1] if i + 1 < len(rows) else []
        sections.append(_Section(name, i - 2, rate, rows[i - 1], row, units, data))
    return sections


def _groups(section: _Section) -> dict[str, dict[str, tuple[int, str]]]:
    """Forward-filled name -> {label: (column, unit)} for the columns after Frame, Sub Frame."""
    out: dict[str, dict[str, tuple[int, str]]] = {}
    current = ""
    for c in range(2, len(section.labels)):
        label = section.labels[c].strip()
        cell = section.names_row[c].strip() if c < len(section.names_row) else ""
        if cell:
            current = cell
        if not label:
            continue  # trailing delimiter
        unit = section.units[c].strip() if c < len(section.units) else ""
        out.setdefault(current, {})[label.upper()] = (c, unit)
    return out


def _describe(section: _Section) -> str:
    groups = _groups(section)
    rate = f"{section.rate_hz:g} Hz" if section.rate_hz is not None else "no rate"
    label_sets = {frozenset(g) for g in groups.values()}
    units = sorted({u for g in groups.values() for _c, u in g.values() if u})
    if label_sets and all(s == {"X", "Y", "Z"} for s in label_sets):
        kind = (f"{len(groups)} marker X/Y/Z groups: a marker-only export, with no rigid-body "
                "rotation to take a heading from")
    elif section.name.lower() == "devices":
        kind = (f"{len(section.labels) - 2} analog device channels in {', '.join(units) or '?'}, "
                "not poses")
    else:
        kind = f"{len(groups)} groups labelled {sorted({x for s in label_sets for x in s})}"
    return f"section {section.name or '(unnamed)'!r} at line {section.line} ({rate}, {kind})"


def _clean_label(label: str) -> str:
    return _TRACKER_PREFIX.sub("", label).strip()


def _aliases(labels: Iterable[str]) -> dict[str, str]:
    """Name a body by its subject when unambiguous: 'create1:create1' -> 'create1'."""
    labels = list(labels)
    by_subject: dict[str, list[str]] = {}
    for lab in labels:
        by_subject.setdefault(lab.split(":", 1)[0], []).append(lab)
    out: dict[str, str] = {}
    for lab in labels:
        subject, _, segment = lab.partition(":")
        out[lab] = subject if (not segment or segment == subject
                               or len(by_subject[subject]) == 1) else lab
    return out


def _rigid_group(label: str, cols: dict[str, tuple[int, str]], section: _Section,
                 source: str) -> _Group:
    def unit_of(keys: Sequence[str], table: dict[str, float], what: str) -> float:
        found = {cols[k][1] for k in keys}
        if len(found) != 1:
            raise ReplayFormatError(f"{source}: body {label!r} in section {section.name!r} has "
                                    f"mixed {what} units {sorted(found)}")
        (unit,) = found
        if not unit:
            raise ReplayFormatError(f"{source}: the units row of section {section.name!r} gives "
                                    f"no {what} unit for body {label!r}")
        if unit.lower() not in table:
            raise ReplayFormatError(f"{source}: body {label!r}: unknown {what} unit {unit!r} "
                                    f"(known: {sorted(table)})")
        return table[unit.lower()]

    return _Group(label, {k: cols[k][0] for k in RIGID_LABELS},
                  unit_of(("TX", "TY", "TZ"), LENGTH_TO_M, "length"),
                  unit_of(("RX", "RY", "RZ"), ANGLE_TO_RAD, "angle"))


def _stated_rotation(section: _Section, group: _Group) -> str | None:
    cols = group.columns.values()
    texts = [section.name, group.label, *(section.names_row[c] for c in cols
                                          if c < len(section.names_row)),
             *(section.labels[c] for c in cols), *(section.units[c] for c in cols
                                                   if c < len(section.units))]
    joined = " ".join(texts).lower()
    if "helical" in joined:
        return "helical"
    if "euler" in joined:
        return "euler_xyz"
    return None


@dataclass(frozen=True, slots=True)
class ReplayData:
    """A parsed export: its frames (MocapFrame, t from 0) and what was chosen, for logging."""

    frames: tuple[MocapFrame, ...]
    section: str
    rate_hz: float
    rotation: str
    bodies: tuple[str, ...]
    skipped_sub_frames: int


def parse_export(text: str, *, names: Iterable[str] | None = None, rotation: Rotation = "auto",
                 source: str = "<csv>") -> ReplayData:
    """Parse the text of a Nexus/Tracker CSV export (pure). Raises ReplayFormatError.

    names: subject names to replay (each must match a body, by 'Subject' or 'Subject:Segment');
    None replays every rigid body. rotation: what RX,RY,RZ are, see the module docstring.
    """
    if rotation not in ("auto", "euler_xyz", "helical"):
        raise ValueError(f"rotation must be 'auto', 'euler_xyz' or 'helical', got {rotation!r}")
    text = text.removeprefix("\ufeff")
    lines = text.splitlines()
    delimiter = _sniff_delimiter(lines, source)
    rows = list(csv.reader(lines, delimiter=delimiter))
    sections = _split_sections(rows, source)
    rigid = [(s, g) for s in sections
             if (g := {lab: cols for lab, cols in _groups(s).items()
                       if set(RIGID_LABELS) <= set(cols)})]
    if not rigid:
        found = "; ".join(_describe(s) for s in sections) or "no sections"
        raise ReplayFormatError(
            f"{source}: no rigid-body section (a Nexus 'Segments' or Tracker 'Objects' export "
            f"with RX,RY,RZ,TX,TY,TZ columns) to replay; found {found}")
    wanted = tuple(names) if names is not None else None
    section, raw_groups = rigid[0]
    if wanted is not None:
        for s, g in rigid:
            al = _aliases(_clean_label(lab) for lab in g)
            if set(wanted) <= set(al) | set(al.values()):
                section, raw_groups = s, g
                break
    if section.rate_hz is None or not (math.isfinite(section.rate_hz) and section.rate_hz > 0):
        raise ReplayFormatError(f"{source}: section {section.name!r}: rate row "
                                f"(line {section.line + 1}) is not a positive number of Hz")
    groups = {_clean_label(lab): _rigid_group(_clean_label(lab), cols, section, source)
              for lab, cols in raw_groups.items()}
    alias = _aliases(groups)
    by_name: dict[str, _Group] = {}
    if wanted is None:
        by_name = {alias[lab]: g for lab, g in groups.items()}
    else:
        lookup = {**{lab: lab for lab in groups}, **{a: lab for lab, a in alias.items()}}
        missing = [n for n in wanted if n not in lookup]
        if missing:
            raise ReplayFormatError(f"{source}: subject(s) {missing} not in section "
                                    f"{section.name!r}; bodies there: {sorted(alias.values())}")
        by_name = {n: groups[lookup[n]] for n in wanted}

    stated = {_stated_rotation(section, g) for g in by_name.values()} - {None}
    if len(stated) > 1 or (rotation != "auto" and stated and stated != {rotation}):
        raise ReplayFormatError(f"{source}: the file labels rotations {sorted(stated)}, "
                                f"but rotation={rotation!r} was asked for")
    decimal_comma = delimiter == ";"
    samples, skipped = _read_rows(section, by_name, decimal_comma, source)
    chosen = rotation if rotation != "auto" else (stated.pop() if stated else None)
    if chosen is None:
        spread = _euler_helical_spread(samples)
        raise ReplayFormatError(
            f"{source}: cannot tell whether RX,RY,RZ in section {section.name!r} are Euler XYZ "
            "or helical angles (an export setting that standard files do not record); pass "
            f"rotation='euler_xyz' or rotation='helical' (on this file the two readings differ "
            f"by up to {math.degrees(spread):.3g}° in heading)")
    frame0 = samples[0][0] if samples else 0
    frames = tuple(
        MocapFrame(frame, (frame - frame0) / section.rate_hz,
                   tuple(BodySample(n, _pose(v, chosen)) for n, v in bodies))
        for frame, bodies in samples)
    return ReplayData(frames, section.name, section.rate_hz, chosen, tuple(by_name), skipped)


_Sample = tuple[float, float, float, float, float, float] | None  # tx, ty, tz [m], r [rad]


def _read_rows(section: _Section, by_name: dict[str, _Group], decimal_comma: bool,
               source: str) -> tuple[list[tuple[int, list[tuple[str, _Sample]]]], int]:
    def number(cell: str, line: int, col: int, what: str) -> float:
        text = cell.strip()
        if decimal_comma and "," in text and "." not in text:
            text = text.replace(",", ".")
        try:
            return float(text)
        except ValueError:
            raise ReplayFormatError(f"{source}: line {line}, column {col + 1} ({what}): "
                                    f"{cell!r} is not a number") from None

    out: list[tuple[int, list[tuple[str, _Sample]]]] = []
    skipped = 0
    last_frame: int | None = None
    for line, cells in section.data:
        frame_f = number(cells[0], line, 0, "Frame")
        sub = number(cells[1], line, 1, "Sub Frame") if len(cells) > 1 and cells[1].strip() \
            else 0.0
        if not (math.isfinite(frame_f) and frame_f == int(frame_f)):
            raise ReplayFormatError(f"{source}: line {line}: Frame {cells[0]!r} is not an integer")
        if sub != 0.0:
            skipped += 1  # device-rate rows between mocap frames
            continue
        frame = int(frame_f)
        if last_frame is not None and frame <= last_frame:
            raise ReplayFormatError(f"{source}: line {line}: Frame {frame} does not increase "
                                    f"(previous {last_frame})")
        last_frame = frame
        bodies: list[tuple[str, _Sample]] = []
        for name, g in by_name.items():
            raw = [cells[c] if c < len(cells) else "" for c in
                   (g.columns[k] for k in RIGID_LABELS)]
            if any(not r.strip() for r in raw):
                bodies.append((name, None))  # a blank cell: occluded in this frame
                continue
            v = [number(r, line, g.columns[k], f"{g.label} {k}")
                 for r, k in zip(raw, RIGID_LABELS, strict=True)]
            if not all(math.isfinite(x) for x in v):
                bodies.append((name, None))
                continue
            a, s = g.angle_scale, g.length_scale
            bodies.append((name, (v[3] * s, v[4] * s, v[5] * s, v[0] * a, v[1] * a, v[2] * a)))
        out.append((frame, bodies))
    return out, skipped


def _yaw(rx: float, ry: float, rz: float, rotation: str) -> float:
    if rotation == "helical":
        return yaw_from_helical(rx, ry, rz)
    return yaw_from_euler_xyz(rx, ry, rz)


def _pose(sample: _Sample, rotation: str) -> Pose2D | None:
    if sample is None:
        return None
    tx, ty, _tz, rx, ry, rz = sample
    try:
        return Pose2D(tx, ty, _yaw(rx, ry, rz, rotation))
    except DegenerateHeading:
        return None


def _euler_helical_spread(samples: list[tuple[int, list[tuple[str, _Sample]]]]) -> float:
    worst = 0.0
    for _frame, bodies in samples:
        for _name, s in bodies:
            if s is None:
                continue
            try:
                d = math.remainder(_yaw(*s[3:], "euler_xyz") - _yaw(*s[3:], "helical"), math.tau)
            except DegenerateHeading:
                continue
            worst = max(worst, abs(d))
    return worst


def load_export(path: str | Path, **kwargs: object) -> ReplayData:
    """Read and parse an export file; I/O errors become ReplayFormatError."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ReplayFormatError(f"{p}: no such file") from None
    except UnicodeDecodeError as err:
        raise ReplayFormatError(f"{p}: not UTF-8 text ({err.reason} at byte {err.start})") from None
    except OSError as err:
        raise ReplayFormatError(f"{p}: cannot read ({err.strerror})") from None
    return parse_export(text, source=str(p), **kwargs)  # type: ignore[arg-type]


class CsvReplaySource:
    """PoseSource replaying an export. speed=1.0: real time; None: as fast as read is called.

    t_capture is file time (0 at the first row); `now()` gives the replay position on the same
    clock, for SanityGate.stale_ids. At the end of the file read returns None at once and
    `exhausted` is True.
    """

    def __init__(self, path: str | Path, names: Iterable[str] | None = None,
                 speed: float | None = 1.0, *, rotation: Rotation = "auto",
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if speed is not None and not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be > 0 or None, got {speed}")
        self.data = load_export(path, names=names, rotation=rotation)
        log.info("replaying %s: section %r, %d frames at %g Hz, bodies %s, rotation %s",
                 path, self.data.section, len(self.data.frames), self.data.rate_hz,
                 list(self.data.bodies), self.data.rotation)
        self._speed = speed
        self._clock = clock
        self._sleep = sleep
        self._index = 0
        self._start: float | None = None
        self._closed = False

    @property
    def exhausted(self) -> bool:
        return self._closed or self._index >= len(self.data.frames)

    def now(self) -> float:
        """Replay position [s of file time]: wall time since the first read × speed."""
        if self._speed is None:
            i = min(self._index, len(self.data.frames)) - 1
            return self.data.frames[i].t_capture if i >= 0 else 0.0
        return 0.0 if self._start is None else (self._clock() - self._start) * self._speed

    def read(self, timeout: float) -> MocapFrame | None:
        if self.exhausted:
            return None
        frame = self.data.frames[self._index]
        if self._speed is not None:
            if self._start is None:
                self._start = self._clock() - frame.t_capture / self._speed
            wait = self._start + frame.t_capture / self._speed - self._clock()
            if wait > 0:
                if wait > timeout:
                    self._sleep(max(timeout, 0.0))
                    return None
                self._sleep(wait)
        self._index += 1
        return frame

    def close(self) -> None:
        self._closed = True
