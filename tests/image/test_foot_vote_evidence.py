"""subject-model 1.18: in the tracklet vote a foot label seen with its foot's other labels counts more
than one labelled alone (``tracklet_foot_evidence``, :func:`label_repair.foot_vote_weights`)."""

from __future__ import annotations

import numpy as np
from kinegait.stages.common.label_repair import foot_vote_weights, tracklet_vote
from kinegait.stages.identify.subject_model import LABELS, SubjectModel

L_ANK, L_HEE, L_TOE = (LABELS.index(n) for n in ("L_ANK", "L_HEE", "L_TOE"))


def _far_stance_toe(n_alone: int = 9, n_ankle: int = 4, n_whole: int = 4):
    """A far foot's toe standing still in the image (candidate 0) while its ankle (1) and heel (2)
    come into view: seen alone for ``n_alone`` frames (the per-frame labeller, on its priors, calls it
    the heel), then with the ankle for ``n_ankle`` frames and with ankle and heel for ``n_whole``
    (labelled toe, as the foot triangle says). Returns tracklet_vote's inputs."""
    t_n = n_alone + n_ankle + n_whole
    time_s = np.arange(t_n) / 30.0
    cen = np.full((t_n, 3, 2), np.nan)
    cen[:, 0] = (300.0, 350.0)
    cen[n_alone:, 1] = (240.0, 300.0)
    cen[n_alone + n_ankle:, 2] = (180.0, 340.0)
    ok = np.isfinite(cen[..., 0])
    lab = np.full((t_n, 14), -1, np.int64)
    lab[:n_alone, L_HEE] = 0
    lab[n_alone:, L_TOE] = 0
    lab[n_alone:, L_ANK] = 1
    lab[n_alone + n_ankle:, L_HEE] = 2
    conf = np.where(lab >= 0, 1.0, 0.0)
    return lab, conf, cen, ok, np.ones((t_n, 3)), time_s, n_alone


def test_lone_far_toe_takes_the_label_its_triangle_gave() -> None:
    lab, conf, cen, ok, score, time_s, n_alone = _far_stance_toe()
    old, _, _ = tracklet_vote(lab, conf, cen, ok, score, time_s, SubjectModel.Config(tracklet_foot_evidence=0.0))
    # version 1.17: 9 lone frames called heel outvote 8 called toe; the toe keeps the heel label
    assert (old[:n_alone, L_HEE] == 0).all()
    assert not (old[:, L_TOE] == 0).any()
    new, _, _ = tracklet_vote(lab, conf, cen, ok, score, time_s, SubjectModel.Config(tracklet_foot_evidence=1.0))
    assert (new[:, L_TOE] == 0).all()
    assert (new[n_alone:, L_ANK] == 1).all()
    assert not (new[:, L_HEE] == 0).any()
    assert (new[-4:, L_HEE] == 2).all()


def test_weights_count_the_foot_and_skip_short_tracklets() -> None:
    lab = np.full((3, 14), -1, np.int64)
    lab[0, L_ANK] = 0  # alone
    lab[1, [L_ANK, L_HEE, L_TOE]] = (0, 1, 2)  # the whole triangle
    lab[2, 3] = 0  # a knee: not a foot label
    w = foot_vote_weights(lab, 0.5)
    assert w[0, L_ANK] == 1.0
    assert (w[1, [L_ANK, L_HEE, L_TOE]] == 2.0).all()
    assert w[2, 3] == 1.0
    tid = np.array([[0, -1, -1], [0, 1, 2], [3, -1, -1]])
    # candidate 0 of frames 0-1 is one two-frame tracklet: shorter than 3 frames, its labels count 1
    w_short = foot_vote_weights(lab, 0.5, tid, min_frames=3)
    assert w_short[1, L_ANK] == 1.0 and w_short[0, L_ANK] == 1.0
    assert w_short[1, L_HEE] == 1.0  # one frame
    assert foot_vote_weights(lab, 0.5, tid, min_frames=2)[1, L_ANK] == 2.0  # two frames: long enough
    assert (foot_vote_weights(lab, 0.0) == 1.0).all()
