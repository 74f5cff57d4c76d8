"""A Vicon Tracker emulator: true poses in, real Tracker UDP Object Stream datagrams out.

The core (`ViconEmulator`) is pure and deterministic for a seed: frame n is captured at
t = n / rate_hz and its datagrams are due at t + latency_s. It adds Gaussian noise
(noise_m on x, y; noise_rad on yaw and on roll/pitch, so the receiver's full Euler XYZ path is
exercised), drops whole frames with probability dropout_p (the frame number is still used, so
the receiver sees a gap), hides subjects during occlusion windows and exchanges two subjects'
names during swap windows. Bytes come from vicon_datagram.pack_datagram (docs/vicon.md).

The shells are thin: `emulate_udp` asks a `get_true_poses()` callable for the world's poses,
steps the core and sends on a UDP socket at the due times; `run_emulator` feeds it from the
loopback world's `TruePose` records (agent.wire, key `<ns>/sim/truth/<id>`) on a Zenoh session
the caller opened (mocap/ may not import agent.transport; the composition root opens it).
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from fiedler.agent.config import ExperimentConfig
from fiedler.agent.core.state import Pose2D
from fiedler.agent.net.wire import (
    KeySpace,
    MsgType,
    RejectCounter,
    Status,
    TruePose,
    decode,
    decode_sample,
)
from fiedler.mocap.vicon_datagram import MM_PER_M, ViconItem, pack_datagram

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Occlusion:
    """`subject` is not seen for t_start <= t < t_end [s]."""

    subject: str
    t_start: float
    t_end: float


@dataclass(frozen=True, slots=True)
class Swap:
    """Subjects `a` and `b` exchange names for t_start <= t < t_end [s] (an identity swap)."""

    a: str
    b: str
    t_start: float
    t_end: float


@dataclass(frozen=True, slots=True)
class EmulatedFrame:
    """One emulated frame: number, capture time [s], send time [s], its datagrams (maybe none)."""

    frame_number: int
    t_capture: float
    t_due: float
    datagrams: tuple[bytes, ...]


@dataclass
class ViconEmulator:
    """Pure Tracker emulator; see the module docstring. Lengths [m], angles [rad], times [s].

    occlusion_style: how an occluded subject is sent, "omit" (left out of the datagram) or
    "zeros" (all six values 0.0); real Tracker behaviour is unverified, so both are testable.
    max_items_per_datagram: split a frame over several datagrams sharing one frame number
    (None: one datagram; real Tracker's behaviour above ~13 objects is unverified).
    """

    subjects: Sequence[str]
    rate_hz: float = 100.0
    noise_m: float = 0.0
    noise_rad: float = 0.0
    latency_s: float = 0.0
    dropout_p: float = 0.0
    occlusions: Sequence[Occlusion] = ()
    swaps: Sequence[Swap] = ()
    seed: int = 0
    occlusion_style: Literal["omit", "zeros"] = "omit"
    max_items_per_datagram: int | None = None
    first_frame: int = 1
    z_m: float = 0.1  # marker-plate height: a non-zero z, like a real object
    _n: int = field(default=0, init=False, repr=False)
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.rate_hz > 0 or not math.isfinite(self.rate_hz):
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz}")
        for name in ("noise_m", "noise_rad", "latency_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
        if not 0.0 <= self.dropout_p < 1.0:
            raise ValueError(f"dropout_p must be in [0, 1), got {self.dropout_p}")
        if self.max_items_per_datagram is not None and self.max_items_per_datagram < 1:
            raise ValueError("max_items_per_datagram must be >= 1")
        self.subjects = tuple(self.subjects)
        self._rng = np.random.default_rng(self.seed)

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    def _name_map(self, t: float) -> dict[str, str]:
        names = {s: s for s in self.subjects}
        for sw in self.swaps:
            if sw.t_start <= t < sw.t_end:
                names[sw.a], names[sw.b] = names[sw.b], names[sw.a]
        return names

    def _occluded(self, subject: str, t: float) -> bool:
        return any(o.subject == subject and o.t_start <= t < o.t_end for o in self.occlusions)

    def step(self, true_poses: Mapping[str, Pose2D]) -> EmulatedFrame:
        """Emulate the next frame from the true poses [m, m, rad] of the subjects.

        Subjects absent from true_poses are treated as occluded. The random draws per frame do
        not depend on occlusion or dropout, so a seed gives the same noise whatever the events.
        """
        n = self._n
        self._n += 1
        t = n * self.dt
        frame_number = self.first_frame + n
        k = len(self.subjects)
        noise = self._rng.standard_normal((k, 5))  # x, y, roll, pitch, yaw per subject
        dropped = self._rng.random() < self.dropout_p
        names = self._name_map(t)
        items: list[ViconItem] = []
        for i, subject in enumerate(self.subjects):
            pose = true_poses.get(subject)
            if pose is None or self._occluded(subject, t):
                if self.occlusion_style == "zeros":
                    items.append(ViconItem(names[subject], (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
                continue
            nx, ny, nrx, nry, nrz = noise[i]
            x = (pose.x + self.noise_m * nx) * MM_PER_M
            y = (pose.y + self.noise_m * ny) * MM_PER_M
            yaw = math.remainder(pose.theta + self.noise_rad * nrz, math.tau)
            items.append(ViconItem(names[subject], (x, y, self.z_m * MM_PER_M),
                                   (self.noise_rad * nrx, self.noise_rad * nry, yaw)))
        datagrams: tuple[bytes, ...] = ()
        if not dropped:
            size = self.max_items_per_datagram or max(len(items), 1)
            chunks = [items[j:j + size] for j in range(0, len(items), size)] or [[]]
            datagrams = tuple(pack_datagram(frame_number, c) for c in chunks)
        return EmulatedFrame(frame_number, t, t + self.latency_s, datagrams)


def send_frames(sock: socket.socket, addr: tuple[str, int], datagrams: Iterable[bytes]) -> int:
    """Send datagrams to addr; returns how many were sent (send errors are logged, not raised)."""
    sent = 0
    for d in datagrams:
        try:
            sock.sendto(d, addr)
            sent += 1
        except OSError as err:
            log.warning("vicon emulator: send to %s failed: %s", addr, err)
    return sent


def emulate_udp(
    emulator: ViconEmulator,
    get_true_poses: Callable[[], Mapping[str, Pose2D]],
    addr: tuple[str, int],
    *,
    stop: threading.Event,
    duration_s: float | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> int:
    """Shell: every 1/rate_hz, read the true poses, step the emulator, send when due.

    Runs until `stop` is set (or duration_s passed); returns the number of datagrams sent.
    The wait is `stop.wait(...)`, so setting `stop` ends the loop at once.
    """
    pending: deque[EmulatedFrame] = deque()
    sent = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        t0 = clock()
        next_capture = 0.0
        while not stop.is_set():
            now = clock() - t0
            if duration_s is not None and now >= duration_s:
                break
            if now >= next_capture:
                pending.append(emulator.step(get_true_poses()))
                next_capture += emulator.dt
            while pending and pending[0].t_due <= now:
                sent += send_frames(sock, addr, pending.popleft().datagrams)
            due = min(next_capture, pending[0].t_due) if pending else next_capture
            stop.wait(max(due - (clock() - t0), 0.0))
    return sent


class TruePoseCache:
    """Latest true pose per subject from TruePose records. on_sample may run on a Zenoh thread:
    it only decodes and stores under a lock (no work in callbacks).

    max_age_s: `poses()` leaves out a subject whose latest record arrived longer ago than this
    (on `clock`), counted in `stale`. A real Tracker never reports a pose it has not measured
    this frame; a cached one, sent as fresh while the world's process or its link stalls, then
    followed by the real one, would look like a jump (v · stall in 10 ms) to the sanity gate,
    which quarantines the body. Left out, it is an occlusion and the gate re-acquires it.
    None: keep every subject's last pose forever.
    """

    def __init__(self, config: ExperimentConfig, keys: KeySpace | None = None, *,
                 max_age_s: float | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if max_age_s is not None and not (math.isfinite(max_age_s) and max_age_s > 0):
            raise ValueError(f"max_age_s must be finite and > 0, got {max_age_s}")
        self.keys = keys or KeySpace(config.runtime.fleet or config.name)
        self._subject = {r.id: r.subject for r in config.robots}
        self._known = frozenset(self._subject)
        self._lock = threading.Lock()
        self._poses: dict[str, tuple[Pose2D, float]] = {}
        self._max_age = max_age_s
        self._clock = clock
        self.rejects = RejectCounter()
        self.stale = 0  # subject-frames left out because their truth was too old

    def on_sample(self, key: str, payload: bytes) -> None:
        with self._lock:
            rec = decode_sample(self.keys, key, payload, self._known, self.rejects)
            if isinstance(rec, TruePose):
                self._poses[self._subject[rec.robot_id]] = (
                    Pose2D(rec.x, rec.y, rec.theta), self._clock())

    def poses(self) -> dict[str, Pose2D]:
        with self._lock:
            if self._max_age is None:
                return {k: p for k, (p, _) in self._poses.items()}
            now = self._clock()
            fresh = {k: p for k, (p, t) in self._poses.items() if now - t <= self._max_age}
            self.stale += len(self._poses) - len(fresh)
            return fresh


def parse_window(text: str, *, names: int) -> tuple[list[str], float, float]:
    """`A:T0:T1` (names=1) or `A:B:T0:T1` (names=2) -> ([names], t0, t1) [s]; ValueError
    with the expected form otherwise (subject names may not contain ':')."""
    form = "SUBJECT:T0:T1" if names == 1 else "SUBJECT_A:SUBJECT_B:T0:T1"
    parts = text.split(":")
    if len(parts) != names + 2 or not all(parts[:names]):
        raise ValueError(f"{text!r}: expected {form} (times in seconds)")
    try:
        t0, t1 = float(parts[names]), float(parts[names + 1])
    except ValueError:
        raise ValueError(f"{text!r}: expected {form}; the times must be numbers") from None
    if not (math.isfinite(t0) and math.isfinite(t1) and 0.0 <= t0 < t1):
        raise ValueError(f"{text!r}: need 0 <= T0 < T1, both finite")
    return parts[:names], t0, t1


def _windows(value: object, names: int) -> list[tuple[list[str], float, float]]:
    if not isinstance(value, list | tuple):
        raise ValueError(f"expected a list of windows, got {value!r}")
    out = []
    for item in value:
        if isinstance(item, str):
            out.append(parse_window(item, names=names))
        elif isinstance(item, Mapping):
            keys = ("subject",) if names == 1 else ("a", "b")
            try:
                out.append(([str(item[k]) for k in keys], float(item["t_start"]),
                            float(item["t_end"])))
            except (KeyError, TypeError, ValueError):
                raise ValueError(f"window {dict(item)!r}: needs {', '.join(keys)}, t_start, "
                                 "t_end") from None
        else:
            raise ValueError(f"window {item!r}: expected a string or a mapping")
    return out


EMULATOR_KEYS = ("noise_m", "noise_rad", "latency_s", "dropout_p", "occlusions", "swaps",
                 "seed", "occlusion_style", "max_items_per_datagram")


def emulator_options(
    config: ExperimentConfig,
    *,
    occlude: Sequence[str] = (),
    swap: Sequence[str] = (),
    **overrides: object,
) -> dict[str, object]:
    """ViconEmulator keyword options for `config`: the simulated mocap's noise_m, noise_rad,
    latency_s and dropout_probability (as dropout_p, a whole-frame drop) from `mocap:`, then
    the `mocap: {vicon_emulator: {...}}` section, then `overrides` (None values ignored);
    `occlude` / `swap` windows are added to the section's.

    occlusions / swaps may be strings `SUBJECT:T0:T1` / `A:B:T0:T1` or mappings
    `{subject, t_start, t_end}` / `{a, b, t_start, t_end}`; they become Occlusion / Swap.
    Raises ValueError naming the bad key or window.
    """
    m = config.mocap
    opts: dict[str, object] = {"noise_m": m.noise_m, "noise_rad": m.noise_rad,
                               "latency_s": m.latency_s, "dropout_p": m.dropout_probability}
    section = (m.model_extra or {}).get("vicon_emulator", {}) or {}
    if not isinstance(section, Mapping):
        raise ValueError(f"mocap.vicon_emulator must be a mapping, got {section!r}")
    unknown = sorted(set(section) - set(EMULATOR_KEYS))
    if unknown:
        raise ValueError(f"mocap.vicon_emulator: unknown keys {unknown}; known: "
                         f"{list(EMULATOR_KEYS)}")
    opts.update(section)
    opts.update({k: v for k, v in overrides.items() if v is not None})
    subjects = {r.subject for r in config.robots}
    occ_in = [*_windows(opts.get("occlusions", []), 1), *_windows(list(occlude), 1)]
    swap_in = [*_windows(opts.get("swaps", []), 2), *_windows(list(swap), 2)]
    occ = [Occlusion(n[0], t0, t1) for n, t0, t1 in occ_in]
    swaps = [Swap(n[0], n[1], t0, t1) for n, t0, t1 in swap_in]
    for sw in swaps:
        if sw.a == sw.b:
            raise ValueError(f"swap {sw.a}:{sw.b}: a subject cannot swap with itself; give "
                             "two different subjects A:B:T0:T1")
    for w in [*occ, *swaps]:
        if not w.t_start < w.t_end:
            raise ValueError(f"window {w}: T0 ({w.t_start}) must be < T1 ({w.t_end})")
    style = opts.get("occlusion_style", "omit")
    if style not in ("omit", "zeros"):
        raise ValueError(f"occlusion_style {style!r}: choose omit or zeros")
    for name in [o.subject for o in occ] + [x for sw in swaps for x in (sw.a, sw.b)]:
        if name not in subjects:
            raise ValueError(f"unknown subject {name!r} in an occlusion/swap; subjects are "
                             f"{sorted(subjects)}")
    opts["occlusions"], opts["swaps"] = occ, swaps
    return opts


def run_emulator(
    config: ExperimentConfig,
    host: str = "127.0.0.1",
    port: int = 51001,
    *,
    session: object,
    stop: threading.Event,
    duration_s: float | None = None,
    keys: KeySpace | None = None,
    wait_for_mocap: bool = False,
    truth_max_age_s: float | None = 0.1,
    **emulator_options: object,
) -> int:
    """Process shell: emulate Tracker for the loopback world of `config` until `stop`.

    session: an open zenoh.Session (subscribed to `<ns>/sim/truth/*`). keys: the fleet's key
    space (default from runtime.fleet or the config name). wait_for_mocap: send nothing until
    the fleet's mocap adapter reports state `running` in its status, so that emulator time 0
    (occlusion and swap windows) is the experiment's t = 0 to within one status period.
    emulator_options go to ViconEmulator (noise_m, noise_rad, latency_s, dropout_p,
    occlusions, swaps, seed, ...); rate_hz defaults to config.mocap.rate_hz or
    config.rate_hz. truth_max_age_s: a subject whose true pose is older than this is left out
    of the frame (see TruePoseCache; None: never). Returns datagrams sent.
    """
    cache = TruePoseCache(config, keys, max_age_s=truth_max_age_s)
    options = {"rate_hz": config.mocap.rate_hz or config.rate_hz, "seed": config.seed,
               **emulator_options}
    emulator = ViconEmulator([r.subject for r in config.robots], **options)  # type: ignore[arg-type]
    mocap_running = threading.Event()

    def on_sample(sample: object) -> None:
        cache.on_sample(str(sample.key_expr), sample.payload.to_bytes())  # type: ignore[attr-defined]

    def on_status(sample: object) -> None:
        rec, _ = decode(sample.payload.to_bytes(), MsgType.STATUS, "mocap")  # type: ignore[attr-defined]
        if isinstance(rec, Status) and rec.body.get("state") == "running":
            mocap_running.set()

    subs = [session.declare_subscriber(cache.keys.truth("*"), on_sample)]  # type: ignore[attr-defined]
    if wait_for_mocap:
        subs.append(session.declare_subscriber(cache.keys.status("mocap"), on_status))  # type: ignore[attr-defined]
    try:
        if wait_for_mocap:
            log.info("vicon emulator: waiting for the mocap adapter to run")
            while not stop.is_set() and not mocap_running.wait(0.05):
                pass
        log.info("vicon emulator: %s -> udp %s:%d at %g Hz", cache.keys.truth("*"), host, port,
                 emulator.rate_hz)
        return emulate_udp(emulator, cache.poses, (host, port), stop=stop, duration_s=duration_s)
    finally:
        for sub in subs:
            sub.undeclare()
        (log.warning if cache.stale else log.info)(
            "vicon emulator: %d subject-frames left out for stale truth (> %s s), %d rejects",
            cache.stale, truth_max_age_s, cache.rejects.total)
