"""Subject-model 1.24: a tie in the tracklet vote goes to the frame's own label."""

from __future__ import annotations

import numpy as np
from kinegait.stages.common.tracklets import vote_labels_with_prior
from kinegait.stages.identify.subject_model import SubjectModel


def _crossed_tracklets() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Two candidates of one foot in two frames, labelled right in both (label 1 on candidate 0, label
    0 on candidate 1), on two tracklets that each jumped from one marker to the other between the
    frames: each tracklet holds label 0 in one frame and label 1 in the other, a tie."""
    lab = np.array([[1, 0], [1, 0]])  # (T, L): candidate per label
    tid = np.array([[0, 1], [1, 0]])  # (T, B): candidate 0 of frame 0 and candidate 1 of frame 1 are one tracklet
    conf = np.ones((2, 2))
    score = np.ones((2, 2))
    return lab, conf, tid, score


def test_a_tie_keeps_the_frames_own_labels() -> None:
    lab, conf, tid, score = _crossed_tracklets()
    old, _ = vote_labels_with_prior(lab, conf, tid, score, 0.0, 0.3, 1.0)
    assert (old == lab[:, ::-1]).all()  # version 1.23: the first tied assignment, both frames swapped
    new, new_conf = vote_labels_with_prior(lab, conf, tid, score, 0.0, 0.3, 1.0, tie_break=True)
    assert (new == lab).all()
    assert np.allclose(new_conf, 0.5)  # the confidence is still the tracklet's vote fraction


def test_the_tie_break_does_not_outvote_a_majority() -> None:
    # a three-frame tracklet labelled 0, 0, 1: its majority label 0 wins in the frame labelled 1
    lab = np.array([[0, -1], [0, -1], [-1, 0]])  # frame 2: label 1 on candidate 0
    tid = np.array([[0, -1], [0, -1], [0, -1]])
    new, _ = vote_labels_with_prior(lab, np.ones((3, 2)), tid, np.ones((3, 2)), 0.0, 0.3, 1.0, tie_break=True)
    assert new[:, 0].tolist() == [0, 0, 0] and new[:, 1].tolist() == [-1, -1, -1]


def test_version_1_20_is_reachable() -> None:
    assert SubjectModel.Config().tracklet_vote_tie_break
    assert not SubjectModel.Config(tracklet_vote_tie_break=False).tracklet_vote_tie_break  # version 1.23
