"""SanityGate: the plausibility filter between every pose source and the robots.

Pure and stateful, with no clock: every time comes in as an argument, in the source's clock
(MocapFrame.t_capture, already corrected by the source's latency when the source knows it, per
agent.ports.MocapFrame; the gate does not correct it again). The rules, in order:

1. Frame numbers: a frame number lower than the last one (out-of-order UDP) is dropped whole;
   a much lower one (by more than `restart_frames`) is taken as the source restarting and
   resets the sequence. Skipped numbers are counted (`frame_gaps`, `frames_skipped`). The
   same number again is allowed, for bodies not yet seen in that frame (a frame split across
   several datagrams); a body repeated within one frame is dropped (`duplicate_body`).
2. Unknown subject names are counted (`unknown_subject`), never published.
3. Occluded bodies (pose None) are never published (`occluded`).
4. Non-finite poses are rejected (`non_finite`).
5. Jump gate: a move from the last accepted pose larger than
   `max_speed_m_s * elapsed + margin_m`, or a turn larger than
   `max_turn_rate_rad_s * elapsed + margin_rad`, is rejected (`jump_rejected`). This catches
   identity swaps and marker-fit flips.
6. Overlap: two bodies closer than `min_separation_m` in one frame are both rejected
   (`overlap_rejected`): two Creates cannot be that close, so one label is on the wrong body.
   The mocap adapter caps it at the experiment's r (`GateConfig.for_experiment`).
7. First acquisition: when an expected start pose is given, the first pose must be within
   `acquire_radius_m` of it (`acquire_rejected`), so labels swapped before the run starts are
   caught too.

Re-acquisition after a jump rejection (the safety decision). A rejected body is *quarantined*:
its allowance is frozen at the value it had at the first rejection, and it is accepted again
only where it could physically be, i.e. back within that frozen allowance of its last accepted
pose (a one-frame glitch heals by itself). It is NOT re-acquired after N consistent frames at the
new place, because a persistent identity swap is exactly that: two labels consistently at the
wrong robots. It is not re-acquired by a growing `speed × elapsed` allowance either, which would
accept a persistent swap after distance/speed seconds. While quarantined the body goes stale,
which the agent must treat as "stop". Only an operator decision ends the quarantine:
`reset(robot_id)` forgets the body's history and the next pose is a fresh acquisition.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any

from fiedler.agent.core.state import Pose2D
from fiedler.agent.interfaces import MocapFrame


@dataclass(frozen=True, slots=True)
class GateConfig:
    """Gate thresholds. Lengths [m], angles [rad], times [s], speeds [m/s, rad/s]."""

    max_speed_m_s: float = 1.0  # Create tops out at 0.5 m/s: 2x headroom for mocap noise
    margin_m: float = 0.05  # noise + one-frame fit jitter allowance
    max_turn_rate_rad_s: float = 8.0  # Create: 2 × 0.5 m/s / 0.235 m ≈ 4.3 rad/s, headroom
    margin_rad: float = 0.35  # ~20°: far above fit noise, far below a 180° fit flip
    stale_after_s: float = 0.2  # 20 frames at 100 Hz; the agent stops on stale poses
    min_separation_m: float | None = 0.2  # Create diameter 0.33 m: closer means a bad label
    acquire_radius_m: float = 0.5  # only used when expected start poses are given
    restart_frames: int = 1000  # a frame number this much lower = the source restarted

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if v is None:
                continue
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"GateConfig.{f.name} must be finite and >= 0, got {v!r}")

    @classmethod
    def from_options(cls, options: Mapping[str, Any] | None) -> GateConfig:
        """Build from a mapping (e.g. the `gate:` block of the YAML `mocap:` section)."""
        options = dict(options or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ValueError(f"unknown gate option(s) {unknown}; known: {sorted(known)}")
        return cls(**options)

    def for_experiment(self, r: float) -> GateConfig:
        """The gate for an experiment whose robots keep d > r [m] (IV.15): two bodies are
        implausible when closer than `min_separation_m` or r, whichever is smaller, so robots
        the experiment lets come closer than a Create's width (point robots, as in the
        paper's Section III example) are not taken for mislabelled ones."""
        sep = self.min_separation_m
        if sep is None or not (math.isfinite(r) and 0.0 < r < sep):
            return self
        return replace(self, min_separation_m=float(r))


@dataclass(frozen=True, slots=True)
class GatedPose:
    """A pose the gate lets through: robot id, pose [m, m, rad], t_capture [s], frame number."""

    robot_id: int
    pose: Pose2D
    t_capture: float
    frame: int


@dataclass(slots=True)
class _Track:
    pose: Pose2D
    t: float
    frozen_dt: float | None = None  # set while quarantined: elapsed at the first rejection
    frame_seen: int = -1


def _angle_diff(a: float, b: float) -> float:
    return abs(math.remainder(a - b, math.tau))


@dataclass
class SanityGate:
    """Stateful plausibility gate; see the module docstring for the rules and re-acquisition."""

    config: GateConfig = field(default_factory=GateConfig)
    subject_to_id: Mapping[str, int] | None = None
    expected_start: Mapping[int, Pose2D] | None = None
    counters: dict[str, int] = field(default_factory=dict)
    _tracks: dict[int, _Track] = field(default_factory=dict, repr=False)
    _ids: set[int] = field(default_factory=set, repr=False)
    _seen_in_frame: dict[int, int] = field(default_factory=dict, repr=False)
    _last_frame: int | None = field(default=None, repr=False)
    _reset_to: dict[int, Pose2D | None] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        for key in ("frames", "frames_out_of_order", "frame_restarts", "frame_gaps",
                    "frames_skipped", "published", "occluded", "non_finite", "unknown_subject",
                    "jump_rejected", "overlap_rejected", "acquire_rejected", "duplicate_body",
                    "reacquired", "resets"):
            self.counters.setdefault(key, 0)
        if self.subject_to_id is not None:
            self._ids.update(self.subject_to_id.values())

    def _count(self, key: str) -> None:
        self.counters[key] = self.counters.get(key, 0) + 1

    def _check_frame_number(self, n: int) -> bool:
        last = self._last_frame
        if last is None or n > last:
            if last is not None and n > last + 1:
                self.counters["frame_gaps"] += 1
                self.counters["frames_skipped"] += n - last - 1
            self._last_frame = n
            return True
        if n == last:
            return True
        if last - n > self.config.restart_frames:
            self.counters["frame_restarts"] += 1
            self._last_frame = n
            self._seen_in_frame.clear()
            return True
        self.counters["frames_out_of_order"] += 1
        return False

    def _plausible(self, track: _Track, pose: Pose2D, t: float) -> bool:
        dt = track.frozen_dt if track.frozen_dt is not None else max(t - track.t, 0.0)
        c = self.config
        dist = math.hypot(pose.x - track.pose.x, pose.y - track.pose.y)
        return (dist <= c.max_speed_m_s * dt + c.margin_m
                and _angle_diff(pose.theta, track.pose.theta)
                <= c.max_turn_rate_rad_s * dt + c.margin_rad)

    def accept(self, frame: MocapFrame,
               subject_to_id: Mapping[str, int] | None = None) -> list[GatedPose]:
        """Gate one frame; returns the poses fit to publish, sorted by robot id."""
        mapping = subject_to_id if subject_to_id is not None else self.subject_to_id
        if mapping is None:
            raise ValueError("SanityGate.accept needs subject_to_id (here or at construction)")
        self._ids.update(mapping.values())
        self._count("frames")
        if not self._check_frame_number(frame.frame):
            return []
        t = frame.t_capture
        candidates: dict[int, Pose2D] = {}
        for body in frame.bodies:
            rid = mapping.get(body.name)
            if rid is None:
                self._count("unknown_subject")
                continue
            if self._seen_in_frame.get(rid) == frame.frame:
                self._count("duplicate_body")
                continue
            self._seen_in_frame[rid] = frame.frame
            if body.pose is None:
                self._count("occluded")
                continue
            if not (body.pose.is_finite() and math.isfinite(t)):
                self._count("non_finite")
                continue
            candidates[rid] = body.pose
        self._reject_overlaps(candidates)
        out: list[GatedPose] = []
        for rid in sorted(candidates):
            pose = candidates[rid]
            if self._admit(rid, pose, t):
                out.append(GatedPose(rid, pose, t, frame.frame))
        self.counters["published"] += len(out)
        return out

    def _reject_overlaps(self, candidates: dict[int, Pose2D]) -> None:
        sep = self.config.min_separation_m
        if sep is None or len(candidates) < 2:
            return
        ids = sorted(candidates)
        bad: set[int] = set()
        for i, a in enumerate(ids):
            for b in ids[i + 1:]:
                pa, pb = candidates[a], candidates[b]
                if math.hypot(pa.x - pb.x, pa.y - pb.y) < sep:
                    bad.update((a, b))
        for rid in bad:
            self._count("overlap_rejected")
            del candidates[rid]

    def _admit(self, rid: int, pose: Pose2D, t: float) -> bool:
        track = self._tracks.get(rid)
        if track is None:
            if rid in self._reset_to:
                start = self._reset_to[rid]
            else:
                start = (self.expected_start or {}).get(rid)
            if start is not None and math.hypot(pose.x - start.x, pose.y - start.y) \
                    > self.config.acquire_radius_m:
                self._count("acquire_rejected")
                return False
            self._reset_to.pop(rid, None)
            self._tracks[rid] = _Track(pose, t)
            return True
        if self._plausible(track, pose, t):
            if track.frozen_dt is not None:
                self._count("reacquired")
            track.pose, track.t, track.frozen_dt = pose, t, None
            return True
        self._count("jump_rejected")
        if track.frozen_dt is None:
            track.frozen_dt = max(t - track.t, 0.0)
        return False

    def stale_ids(self, now: float) -> list[int]:
        """Robot ids with no accepted pose newer than now − stale_after_s (or none yet), sorted.

        `now` must be on the same clock as the frames' t_capture.
        """
        limit = now - self.config.stale_after_s
        return sorted(rid for rid in self._ids
                      if (tr := self._tracks.get(rid)) is None or tr.t < limit
                      or tr.frozen_dt is not None)

    def quarantined_ids(self) -> list[int]:
        """Robot ids rejected by the jump gate and not yet back (they need `reset`)."""
        return sorted(rid for rid, tr in self._tracks.items() if tr.frozen_dt is not None)

    def reset(self, robot_id: int, expected: Pose2D | None = None) -> None:
        """Operator action: forget a body's history; its next pose is a fresh acquisition.

        With `expected`, that pose must lie within acquire_radius_m of it (the operator says
        where the robot is); without, any pose is taken (the start pose no longer applies).
        """
        self._tracks.pop(robot_id, None)
        self._reset_to[robot_id] = expected
        self._count("resets")
