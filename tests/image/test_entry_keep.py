"""Step 4c keeps a label a long image tracklet carries (subject-model 1.14, entry_keep_frames): the
knees entering the image, one hidden for a frame, the per-frame hint swapped."""

from __future__ import annotations

import numpy as np
from kinegait.stages.common.label_repair import backtrack_entry, entry_tracklet_labels
from kinegait.stages.common.tracklets import backtrack_labels
from kinegait.stages.identify.subject_model import SubjectModel

# image positions (px) of a simulated walkway entry (cohort seed 3, S01_T03 frames 13-20): the right
# knee (slot 0) slow and seen throughout, the left knee (slot 1) fast, hidden in frame 1, its
# constant-velocity prediction from frames 2-3 carried back to frame 0 lands 3.7 px off
_R = [(8.8, 255.5), (10.5, 256.3), (11.6, 256.4), (12.9, 256.5), (14.0, 256.5), (16.4, 256.6), (19.5, 257.5),
      (22.0, 258.0)]
_L = [(5.6, 258.3), (np.nan, np.nan), (28.1, 252.3), (37.5, 249.5), (46.0, 245.5), (53.5, 243.3), (60.2, 243.4),
      (66.0, 243.5)]


def _knees() -> tuple[np.ndarray, ...]:
    cen = np.stack([np.array(_R), np.array(_L)], axis=1)  # (T, 2 slots, 2)
    t_n = len(cen)
    ok = np.isfinite(cen[..., 0])
    time_s = np.arange(t_n) / 30.0
    lab = np.tile(np.array([[0, 1]]), (t_n, 1))  # voted: label j on slot j, right
    lab[1, 1] = -1  # hidden
    lab[0, 1] = -1  # the left knee's one-frame tracklet got no label
    hint = lab.copy()
    hint[0] = [1, 0]  # the per-frame labeller swapped the knees in frame 0
    tid = np.where(ok, np.array([[0, 2]]), -1)  # the right knee one tracklet of 8 frames
    tid[0, 1] = 1  # the left knee's frame 0: a tracklet of its own
    return lab, cen, ok, time_s, hint, tid


def test_a_long_tracklets_label_survives_a_wrong_hint() -> None:
    lab, cen, ok, time_s, hint, tid = _knees()
    conf = np.where(lab >= 0, 0.9, 0.0)
    score = np.full(ok.shape, 0.8)
    new, _ = backtrack_entry(lab, conf, hint, cen, ok, score, time_s, SubjectModel.Config(), tids=[tid])
    assert (new[0] == [0, 1]).all()  # right knee kept, the left knee's candidate gets the left label
    v113 = SubjectModel.Config(entry_keep_frames=0, entry_change_cost=0.5, entry_skip_widened=True)
    old, _ = backtrack_entry(lab, conf, hint, cen, ok, score, time_s, v113, tids=[tid])
    assert (old[0] == [1, 0]).all()  # version 1.13 swapped them (its costs: 1.15 changed them too)


def test_a_kept_label_moves_where_that_saves_more_than_the_margin() -> None:
    lab, cen, ok, time_s, hint, tid = _knees()
    keep = entry_tracklet_labels(lab, tid, 2, 5)
    assert keep[:2, 0].all() and not keep[:, 1].any()
    kw = {"hint": hint, "change_cost": 0.5, "keep": keep}
    assert (backtrack_labels(lab, cen, ok, time_s, 2, keep_margin=1.0, **kw)[0] == [0, 1]).all()
    # the swap saves 0.19 cost units (the nearer predictions, the hint): a margin below that lets it
    assert (backtrack_labels(lab, cen, ok, time_s, 2, keep_margin=0.1, **kw)[0] == [1, 0]).all()


def test_only_long_whole_tracklets_reaching_the_anchor_are_kept() -> None:
    lab, _cen, _ok, _time_s, _hint, tid = _knees()
    assert not entry_tracklet_labels(lab, tid, 2, 9).any()  # 8 frames < 9
    mixed = lab.copy()
    mixed[5, 0] = -1  # the tracklet's label missing in one frame: the vote did not give it throughout
    assert not entry_tracklet_labels(mixed, tid, 2, 5)[:, 0].any()
    short = tid.copy()
    short[2:, 0] = 3  # the right knee's frames 0-1 a tracklet that ends before the anchor
    assert not entry_tracklet_labels(lab, short, 2, 2)[:, 0].any()
    assert not entry_tracklet_labels(lab, tid, 2, 5)[2:].any()  # the anchor and later frames: not step 4c's
