"""SanityGate: occlusion, non-finite, stale, jump gate and quarantine, frame gaps, overlap."""

from __future__ import annotations

import math

import pytest
from fiedler.agent.core.state import Pose2D
from fiedler.agent.interfaces import BodySample, MocapFrame
from fiedler.mocap.sanity import GateConfig, SanityGate

IDS = {"create1": 1, "create2": 2}
DT = 0.01


def frame(n: int, **poses: Pose2D | None) -> MocapFrame:
    return MocapFrame(n, n * DT, tuple(BodySample(k, v) for k, v in poses.items()))


def gate(**cfg: float | None) -> SanityGate:
    return SanityGate(GateConfig(**cfg), IDS)  # type: ignore[arg-type]


A = Pose2D(0.0, 0.0, 0.0)
B = Pose2D(2.0, 0.0, math.pi)


def test_poses_pass_with_id_time_and_frame() -> None:
    out = gate().accept(frame(1, create1=A, create2=B))
    assert [(g.robot_id, g.pose, g.t_capture, g.frame) for g in out] == [
        (1, A, 0.01, 1), (2, B, 0.01, 1)]


def test_occluded_body_publishes_nothing() -> None:
    g = gate()
    assert [p.robot_id for p in g.accept(frame(1, create1=None, create2=B))] == [2]
    assert g.counters["occluded"] == 1


def test_non_finite_pose_is_rejected() -> None:
    g = gate()
    assert g.accept(frame(1, create1=Pose2D(math.nan, 0.0, 0.0))) == []
    assert g.accept(frame(2, create1=Pose2D(0.0, 0.0, math.inf))) == []
    assert g.counters["non_finite"] == 2


def test_unknown_subject_is_counted_not_published() -> None:
    g = gate()
    assert g.accept(frame(1, wand=A)) == []
    assert g.counters["unknown_subject"] == 1


def test_swapped_identity_is_rejected_and_stays_quarantined() -> None:
    g = gate()
    g.accept(frame(1, create1=A, create2=B))
    # Tracker swaps the two labels and keeps them swapped, consistently, for 5 s.
    for n in range(2, 502):
        assert g.accept(frame(n, create1=B, create2=A)) == []
    assert g.counters["jump_rejected"] == 2 * 500
    assert g.quarantined_ids() == [1, 2]
    assert g.stale_ids(now=5.02) == [1, 2]


def test_one_frame_glitch_heals_by_itself() -> None:
    g = gate()
    g.accept(frame(1, create1=A, create2=B))
    assert g.accept(frame(2, create1=B, create2=A)) == []
    out = g.accept(frame(3, create1=Pose2D(0.002, 0.0, 0.0), create2=B))
    assert [p.robot_id for p in out] == [1, 2]
    assert g.counters["reacquired"] == 2
    assert g.quarantined_ids() == []


def test_operator_reset_ends_quarantine() -> None:
    g = gate()
    g.accept(frame(1, create1=A))
    far = Pose2D(1.0, 1.0, 0.0)
    assert g.accept(frame(2, create1=far)) == []
    g.reset(1)
    assert [p.pose for p in g.accept(frame(3, create1=far))] == [far]


def test_move_within_speed_times_elapsed_passes_after_occlusion() -> None:
    g = gate(max_speed_m_s=1.0, margin_m=0.05)
    g.accept(frame(1, create1=A))
    for n in range(2, 102):  # occluded for 1 s while the robot drives 0.5 m
        g.accept(frame(n, create1=None))
    assert len(g.accept(frame(102, create1=Pose2D(0.5, 0.0, 0.0)))) == 1


def test_heading_flip_is_rejected() -> None:
    g = gate()
    g.accept(frame(1, create1=A))
    assert g.accept(frame(2, create1=Pose2D(0.0, 0.0, math.pi))) == []


def test_overlapping_bodies_are_both_rejected() -> None:
    g = gate(min_separation_m=0.2)
    assert g.accept(frame(1, create1=A, create2=Pose2D(0.05, 0.0, 0.0))) == []
    assert g.counters["overlap_rejected"] == 2


def test_the_overlap_rule_never_rejects_what_the_experiment_allows() -> None:
    """Capped at the experiment's r: robots the controller lets come within 0.1 m (point
    robots, r = 0.05 m, the paper's Section III) are not taken for mislabelled ones, while for
    Creates (r = 0.4 m) the 0.2 m rule stands; None (rule off) stays off."""
    close = Pose2D(0.1, 0.0, 0.0)
    for r, kept in ((0.05, 2), (0.4, 0)):
        g = SanityGate(GateConfig(min_separation_m=0.2).for_experiment(r), IDS)
        assert len(g.accept(frame(1, create1=A, create2=close))) == kept, r
    assert GateConfig(min_separation_m=None).for_experiment(0.05).min_separation_m is None
    assert GateConfig().for_experiment(0.05).min_separation_m == 0.05


def test_first_pose_far_from_expected_start_is_rejected() -> None:
    g = SanityGate(GateConfig(acquire_radius_m=0.3), IDS, expected_start={1: A, 2: B})
    assert [p.robot_id for p in g.accept(frame(1, create1=B, create2=A))] == []
    assert g.counters["acquire_rejected"] == 2
    assert len(g.accept(frame(2, create1=A, create2=B))) == 2


def test_frame_gaps_and_out_of_order_frames_are_counted() -> None:
    g = gate()
    g.accept(frame(10, create1=A))
    g.accept(frame(14, create1=A))
    assert (g.counters["frame_gaps"], g.counters["frames_skipped"]) == (1, 3)
    assert g.accept(frame(12, create1=A)) == []
    assert g.counters["frames_out_of_order"] == 1


def test_source_restart_resets_the_frame_sequence() -> None:
    g = gate(restart_frames=100)
    g.accept(frame(5000, create1=A))
    assert len(g.accept(MocapFrame(1, 50.01, (BodySample("create1", A),)))) == 1
    assert g.counters["frame_restarts"] == 1


def test_frame_split_over_datagrams_is_accepted_once_per_body() -> None:
    g = gate()
    assert len(g.accept(frame(1, create1=A))) == 1
    assert len(g.accept(frame(1, create2=B))) == 1
    assert g.accept(frame(1, create1=A)) == []
    assert g.counters["duplicate_body"] == 1


def test_stale_after_threshold() -> None:
    g = gate(stale_after_s=0.2)
    assert g.stale_ids(now=0.0) == [1, 2]  # never seen
    g.accept(frame(1, create1=A, create2=B))
    assert g.stale_ids(now=0.2) == []
    g.accept(frame(30, create2=B))
    assert g.stale_ids(now=0.3) == [1]


def test_gate_config_refuses_bad_values_and_unknown_options() -> None:
    with pytest.raises(ValueError):
        GateConfig(max_speed_m_s=-1.0)
    with pytest.raises(ValueError, match="unknown gate option"):
        GateConfig.from_options({"max_sped": 1.0})
    assert GateConfig.from_options({"margin_m": 0.1}).margin_m == 0.1
