"""Subject-model 1.24-1.25: a tie in the tracklet vote goes to the frame's own label (since 1.25 only
within a side: between the sides the near side's label keeps winning)."""

from __future__ import annotations

import numpy as np
from kinegait.stages.common.tracklets import vote_labels_with_prior
from kinegait.stages.identify.subject_model import SubjectModel


def _crossed_tracklets() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Two candidates of one foot in two frames, labelled right in both (label 1 on candidate 0, label
    0 on candidate 1), on two tracklets that each jumped from one marker to the other between the
    frames: each tracklet holds label 0 in one frame and label 1 in the other, a tie."""
    # (T, L = 4): candidate per label; labels 0, 1 are one side's (the halves of L are the two sides)
    lab = np.array([[1, 0, -1, -1], [1, 0, -1, -1]])
    tid = np.array([[0, 1], [1, 0]])  # (T, B): candidate 0 of frame 0 and candidate 1 of frame 1 are one tracklet
    conf = np.ones((2, 4))
    score = np.ones((2, 2))
    return lab, conf, tid, score


def test_a_tie_keeps_the_frames_own_labels() -> None:
    lab, conf, tid, score = _crossed_tracklets()
    old, _ = vote_labels_with_prior(lab, conf, tid, score, 0.0, 0.3, 1.0)
    assert (old[:, :2] == lab[:, 1::-1]).all()  # version 1.23: the first tied assignment, both frames swapped
    new, new_conf = vote_labels_with_prior(lab, conf, tid, score, 0.0, 0.3, 1.0, tie_break="same-side")
    assert (new == lab).all()
    assert np.allclose(new_conf[:, :2], 0.5)  # the confidence is still the tracklet's vote fraction


def test_the_tie_break_does_not_outvote_a_majority() -> None:
    # a three-frame tracklet labelled 0, 0, 1: its majority label 0 wins in the frame labelled 1
    lab = np.array([[0, -1], [0, -1], [-1, 0]])  # frame 2: label 1 on candidate 0
    tid = np.array([[0, -1], [0, -1], [0, -1]])
    new, _ = vote_labels_with_prior(lab, np.ones((3, 2)), tid, np.ones((3, 2)), 0.0, 0.3, 1.0, tie_break="same-side")
    assert new[:, 0].tolist() == [0, 0, 0] and new[:, 1].tolist() == [-1, -1, -1]


def test_a_tie_between_the_sides_goes_to_the_near_side() -> None:
    """A candidate whose tracklet holds the near heel (label 0) in one frame and the far toe (label 1 of
    the far half) in the other: the far label's per-frame vote wins with "any" (1.24), the near side's
    label with "same-side" (1.25) and "none" (1.23)."""
    lab = np.array([[0, -1], [-1, 0]])  # (T, L = 2: one near label, one far): frame 1 calls candidate 0 far
    tid = np.array([[0], [0]])
    args = (lab, np.ones((2, 2)), tid, np.ones((2, 1)), 0.0, 0.3, 1.0)
    assert vote_labels_with_prior(*args, tie_break="any")[0][1].tolist() == [-1, 0]
    assert vote_labels_with_prior(*args, tie_break="same-side")[0][1].tolist() == [0, -1]
    assert vote_labels_with_prior(*args, tie_break="none")[0][1].tolist() == [0, -1]


def test_versions_1_23_and_1_24_are_reachable() -> None:
    assert SubjectModel.Config().tracklet_vote_tie_break == "same-side"
    assert SubjectModel.Config(tracklet_vote_tie_break="none").tracklet_vote_tie_break == "none"  # version 1.23
    assert SubjectModel.Config(tracklet_vote_tie_break="any").tracklet_vote_tie_break == "any"  # version 1.24
