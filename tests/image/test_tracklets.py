"""Carrying labels across image tracklet breaks (stages/common/tracklets.extend_labels) and the
subject model's version-1.2 additions around the vote (foot fill, label extension, foot midline)."""

from __future__ import annotations

import numpy as np
from kinegait.stages.common.foot_model import fill_unlabelled_feet, label_feet_batch
from kinegait.stages.common.tracklets import extend_labels
from kinegait.stages.identify.subject_model import SubjectModel


def _walk(t_n: int = 10) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two markers moving 5 px a frame, 40 px apart: (cen (T, 2, 2), ok, time_s)."""
    x = 100.0 + 5.0 * np.arange(t_n)
    cen = np.stack([np.column_stack([x, np.full(t_n, 200.0)]), np.column_stack([x, np.full(t_n, 240.0)])], axis=1)
    return cen, np.ones((t_n, 2), bool), np.arange(t_n) / 30.0


def test_extend_labels_bridges_a_break_forward_and_backward() -> None:
    cen, ok, time_s = _walk()
    lab = np.full((10, 3), -1, np.int64)
    lab[2:6, 0] = 0  # label 0 on marker 0 in frames 2-5 only
    lab[:, 1] = 1    # label 1 on marker 1 throughout
    out = extend_labels(lab, cen, ok, time_s)
    assert out[:, 0].tolist() == [0] * 10  # carried forward to 6-9 and backward to 0-1
    assert out[:, 1].tolist() == [1] * 10
    assert lab[0, 0] == -1  # the input is not changed


def test_extend_labels_never_takes_a_labelled_or_ambiguous_candidate() -> None:
    cen, ok, time_s = _walk()
    lab = np.full((10, 2), -1, np.int64)
    lab[:5, 0] = 0
    lab[5:, 1] = 0   # from frame 5 the candidate at label 0's prediction holds label 1
    assert (extend_labels(lab, cen, ok, time_s)[5:, 0] == -1).all()
    # a second candidate 1.5 px from the prediction: ambiguous, the label stays missing
    cen2 = cen.copy()
    cen2[:, 1] = cen[:, 0] + np.array([0.0, 1.5])
    lab2 = np.full((10, 1), -1, np.int64)
    lab2[:5, 0] = 0
    assert (extend_labels(lab2, cen2, ok, time_s)[5:, 0] == -1).all()
    # a dropped frame (gap longer than max_dt_s) is not bridged
    t_gap = time_s.copy()
    t_gap[5:] += 0.5
    assert (extend_labels(lab2[:, :1], cen, ok, t_gap)[5:, 0] == -1).all()


_MODEL = {"heights_m": {0: 1.4, 1: 0.9, 2: 0.7, 3: 0.5, 4: 0.08, 5: 0.04, 6: 0.03}, "AH": 0.067, "AT": 0.155,
          "HT": 0.22, "KA": 0.43, "foot_max_m": 0.3}


def _feet() -> np.ndarray:
    """Floor coords (forward, w, h) of a right (w = -0.1) and a left foot (w = +0.1)."""
    foot = np.array([[0.0, 0.0, 0.08], [-0.06, 0.0, 0.045], [0.15, 0.0, 0.035]])  # ankle, heel, toe
    return np.vstack([foot + np.array([0.0, -0.1, 0.0]), foot + np.array([0.5, 0.1, 0.0])])


def test_label_feet_prior_fixes_labels() -> None:
    fc = _feet()[None]
    nan = np.full((1, 2), np.nan)
    free, _ = label_feet_batch(fc, _MODEL, np.array([0.0]), nan, nan, far_lateral_cost=0.0)
    assert free[0].tolist() == [0, 1, 2, 3, 4, 5]
    prior = np.zeros((1, 6, 6))
    prior[0, 0, 3] = -100.0  # candidate 0 must be L_ANK
    forced, _ = label_feet_batch(fc, _MODEL, np.array([0.0]), nan, nan, far_lateral_cost=0.0, prior=prior)
    assert forced[0, 0] == 3 and sorted(forced[0].tolist()) == list(range(6))


def test_fill_unlabelled_feet_gives_free_labels_only() -> None:
    fc = _feet()[None].repeat(2, axis=0)  # (T=2, B=6, 3)
    ok = np.ones((2, 6), bool)
    score = np.ones((2, 6))
    lab = np.full((2, 14), -1, np.int64)
    cols = [4, 5, 6, 11, 12, 13]
    lab[:, cols] = np.arange(6)
    lab[1, 11] = -1  # frame 1: L_ANK lost by the vote, its candidate 3 unlabelled
    lab[1, 12] = -1  # L_HEE lost too, and its candidate 4 holds a knee label: it stays a knee
    lab[1, 10] = 4
    conf = np.zeros((2, 14))
    before = lab.copy()
    cfg = SubjectModel.Config(far_lateral_cost=0.0, foot_midline_offset_m=0.0)
    fill_unlabelled_feet(lab, conf, ok, fc, _MODEL, 0.0, cfg, score)
    assert (lab[0] == before[0]).all()  # a complete frame is left alone
    assert lab[1, 11] == 3 and conf[1, 11] == 0.5  # candidate 3 takes the free L_ANK
    assert lab[1, 12] == -1 and lab[1, 10] == 4
    assert (lab[1, [4, 5, 6, 13]] == before[1, [4, 5, 6, 13]]).all()  # voted labels stay


def test_version_1_1_is_reachable() -> None:
    new = SubjectModel.Config()
    assert (new.fill_feet, new.extend_labels, new.foot_midline_offset_m) == (True, True, 0.05)
    assert SubjectModel.version == "1.37"  # 1.37: test_absent_heel.py; 1.36: test_lateral_smoothing.py; 1.35: test_label_run_cuts.py; 1.34: test_foot_plane_boundary.py; 1.33: test_exit_release.py, test_far_shoulder_plane.py; 1.32: test_exit_release.py; 1.31: test_border_feet.py; 1.30: test_extend_coast.py; 1.29: test_midline_drift.py; 1.28: test_reappear_majority.py; 1.27: test_far_shoulder_plane.py; 1.26: test_exit_release.py; 1.24-1.25: test_vote_tie_break.py; 1.23: test_relabel_image_track.py; 1.22: test_entry_hint_fallback.py; 1.21: test_floating_markers.py (wider retry); 1.20: test_short_track_check.py (backward pass); 1.18: test_foot_vote_evidence.py (foot-evidence vote weights); 1.17: test_far_shoulder.py (far shoulder height); 1.16: test_side_planes.py (drifting far plane); 1.3: entry back-tracking (test_identify_entry.py, 1.14: test_entry_keep.py), 1.4: floor mask, 1.5-1.6: thighs, 1.12: test_tracklet_reappear.py, 1.13: test_short_track_check.py
    SubjectModel.Config(fill_feet=False, extend_labels=False, foot_midline_offset_m=0.10)  # version 1.1
