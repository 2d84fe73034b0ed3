"""subject-model 1.13 (step 4e): labels of one-frame image tracklets, where two markers pass within a
few pixels and the linker refused the links, are re-assigned from the labels' own image tracks."""

from __future__ import annotations

import numpy as np
from kinegait.stages.common.label_repair import short_track_check
from kinegait.stages.identify.subject_model import LABELS, SubjectModel

R_HEE, L_TOE = LABELS.index("R_HEE"), LABELS.index("L_TOE")
R_FEM, L_KNE = LABELS.index("R_FEM"), LABELS.index("L_KNE")
T_N, PASS = 12, 7


def _passing_feet() -> tuple[np.ndarray, ...]:
    """A swing heel (candidate 0: R_HEE, 10 px/frame to the right) passing the other foot's stance
    toe (candidate 1: L_TOE, still), 4 px from it in frame 7, where the toe appears (hidden before);
    in frame 7 each candidate is a tracklet of one frame and the labels are swapped there, as the
    per-frame labeller gave them."""
    time_s = np.arange(T_N) / 30.0
    t = np.arange(T_N, dtype=np.float64)
    cen = np.full((T_N, 2, 2), np.nan)
    cen[:, 0] = np.column_stack([250.0 + 10.0 * t, np.full(T_N, 318.9)])
    cen[PASS:, 1] = [318.5, 322.6]
    ok = np.isfinite(cen[..., 0])
    lab = np.full((T_N, 14), -1, np.int64)
    lab[:, R_HEE] = 0
    lab[PASS:, L_TOE] = 1
    lab[PASS, [R_HEE, L_TOE]] = [1, 0]  # swapped
    # tracklets: the heel's before and after frame 7, the toe's after it, one-frame ones in frame 7
    tid = np.full((T_N, 2), -1, np.int64)
    tid[:PASS, 0] = 0
    tid[PASS + 1:, 0] = 1
    tid[PASS + 1:, 1] = 2
    tid[PASS] = [3, 4]
    return lab, cen, ok, time_s, tid


def test_swap_at_a_pass_is_undone() -> None:
    lab, cen, ok, time_s, tid = _passing_feet()
    before = lab.copy()
    new = short_track_check(lab, cen, ok, time_s, tid, (0, T_N))
    assert np.array_equal(lab, before)  # the input is not changed
    assert new[PASS, R_HEE] == 0 and new[PASS, L_TOE] == 1
    rest = np.arange(T_N) != PASS
    assert np.array_equal(new[rest], lab[rest])


def test_entry_frames_and_long_tracklets_left_alone() -> None:
    lab, cen, ok, time_s, tid = _passing_feet()
    # frame 7 before the entry anchor: step 4c's business
    assert np.array_equal(short_track_check(lab, cen, ok, time_s, tid, (PASS + 1, T_N)), lab)
    # the candidates of frame 7 on tracklets the vote already followed (one id through the trial)
    long = np.where(ok, np.arange(2)[None, :], -1)
    assert np.array_equal(short_track_check(lab, cen, ok, time_s, long, (0, T_N)), lab)


def test_margin() -> None:
    lab, cen, ok, time_s, tid = _passing_feet()
    # swapped, the toe label lies 4 px (the gate) off its still track, the heel label 4 px off its
    # track of 10 px steps (4 / (1 + 0.3 x 10) = 1): a margin above the gain (5 -> 0) keeps the labels
    assert short_track_check(lab, cen, ok, time_s, tid, (0, T_N), margin_px=4.5)[PASS, R_HEE] == 0
    assert np.array_equal(short_track_check(lab, cen, ok, time_s, tid, (0, T_N), margin_px=5.5), lab)


def _reappearing_knee() -> tuple[np.ndarray, ...]:
    """A far knee (candidate 1, 5 px/frame to the right) hidden in frame 5, then seen in frames 6-8
    beside the near femur marker (candidate 0, labelled R_FEM on one tracklet through the trial) as
    one-frame tracklets the vote left unlabelled, and labelled L_KNE on its tracklets before and after."""
    time_s = np.arange(T_N) / 30.0
    t = np.arange(T_N, dtype=np.float64)
    cen = np.full((T_N, 2, 2), np.nan)
    cen[:, 0] = np.column_stack([420.0 + 2.0 * t, np.full(T_N, 268.0)])
    cen[:, 1] = np.column_stack([400.0 + 5.0 * t, np.full(T_N, 271.0)])
    cen[5, 1] = np.nan
    ok = np.isfinite(cen[..., 0])
    lab = np.full((T_N, 14), -1, np.int64)
    lab[:, R_FEM] = 0
    lab[:5, L_KNE] = 1
    lab[9:, L_KNE] = 1
    tid = np.full((T_N, 2), -1, np.int64)
    tid[:, 0] = 0
    tid[:5, 1] = 1
    tid[9:, 1] = 2
    tid[6:9, 1] = [3, 4, 5]
    return lab, cen, ok, time_s, tid


def test_backward_pass_repairs_a_reappearing_marker() -> None:
    """Version 1.20: forward, frames 6 and 7 have no prediction of the knee (hidden before them, its
    frames after not yet repaired) and only frame 8 gets it back; the backward pass reaches all three."""
    lab, cen, ok, time_s, tid = _reappearing_knee()
    fwd = short_track_check(lab, cen, ok, time_s, tid, (0, T_N))
    assert fwd[8, L_KNE] == 1
    assert (fwd[6:8, L_KNE] == -1).all()
    both = short_track_check(lab, cen, ok, time_s, tid, (0, T_N), backward=True)
    assert (both[6:9, L_KNE] == 1).all()
    assert (both[:, R_FEM] == 0).all()
    rest = np.r_[0:6, 9:T_N]
    assert np.array_equal(both[rest], lab[rest])
    # the backward pass keeps to the span too
    assert np.array_equal(short_track_check(lab, cen, ok, time_s, tid, (9, T_N), backward=True), lab)


def test_backward_pass_keeps_the_swap_repair() -> None:
    lab, cen, ok, time_s, tid = _passing_feet()
    assert np.array_equal(short_track_check(lab, cen, ok, time_s, tid, (0, T_N), backward=True),
                          short_track_check(lab, cen, ok, time_s, tid, (0, T_N)))


def test_version_1_12_is_reachable() -> None:
    assert SubjectModel.Config().short_track_check
    assert not SubjectModel.Config(short_track_check=False).short_track_check  # version 1.12
    assert SubjectModel.Config().short_track_backward
    assert not SubjectModel.Config(short_track_backward=False).short_track_backward  # version 1.19
