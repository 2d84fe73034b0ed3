"""Entry back-tracking and exit tracking of the subject-model labels (identify step 4c), and the
toe-ahead-of-ankle foot term (subject-model 1.3)."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.common.foot_model import label_feet
from kinegait.stages.common.label_repair import backtrack_entry, entry_anchor
from kinegait.stages.common.tracklets import backtrack_labels
from kinegait.stages.identify.subject_model import SubjectModel


def _entry_case() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A stance foot marker (label 0, still), a swing foot marker passing it at 15 px/frame
    (label 1) and a body marker (label 2), candidate slots shuffled per frame. The per-frame labels
    swap the two foot markers in frames 0 and 1 and put the stance label on the swing marker in
    frame 2 (a tracklet that jumped between the two as they passed); frames 3 on are right."""
    t_n = 10
    time_s = np.arange(t_n) / 30.0
    truth = np.zeros((t_n, 3, 2))
    truth[:, 0] = [100.0, 300.0]
    truth[:, 1, 0] = 60.0 + 15.0 * np.arange(t_n)
    truth[:, 1, 1] = 303.0
    truth[:, 2, 0] = 50.0 + 8.0 * np.arange(t_n)
    truth[:, 2, 1] = 200.0
    rng = np.random.default_rng(1)
    perm = np.array([rng.permutation(3) for _ in range(t_n)])  # slot -> marker
    cen = np.take_along_axis(truth, perm[..., None], axis=1)
    slot = np.argsort(perm, axis=1)  # marker -> slot
    ok = np.ones((t_n, 3), bool)
    lab = slot.copy()  # label j = marker j: the right labels
    lab[:2, 0], lab[:2, 1] = slot[:2, 1], slot[:2, 0]
    lab[2, 0], lab[2, 1] = slot[2, 1], -1
    return lab, cen, ok, time_s, slot


def test_backtrack_labels_fixes_the_entry_frames() -> None:
    lab, cen, ok, time_s, slot = _entry_case()
    before = lab.copy()
    new = backtrack_labels(lab, cen, ok, time_s, start=3)
    assert (lab == before).all()  # pure
    assert (new == slot).all()
    assert (lab[:3] != slot[:3]).any()  # the case needs fixing (version 1.2 keeps these labels)


def test_backtrack_labels_leaves_the_anchor_and_later_frames() -> None:
    lab, cen, ok, time_s, _slot = _entry_case()
    lab[6] = -1  # a later frame's labels are not the back-tracking's business
    new = backtrack_labels(lab, cen, ok, time_s, start=3)
    assert (new[3:] == lab[3:]).all()


def test_backtrack_labels_keeps_a_label_first_seen_in_an_entry_frame() -> None:
    lab, cen, ok, time_s, slot = _entry_case()
    lab = np.concatenate([lab, np.full((len(lab), 1), -1)], axis=1)  # label 3, never seen after frame 0
    cen = np.concatenate([cen, np.full((len(cen), 1, 2), np.nan)], axis=1)
    cen[0, 3] = [10.0, 150.0]
    ok = np.isfinite(cen[..., 0])
    lab[0, 3] = 3
    new = backtrack_labels(lab, cen, ok, time_s, start=3)
    assert new[0, 3] == 3 and (new[:, :3] == slot).all()


def test_the_per_frame_label_decides_between_two_near_predictions() -> None:
    """Two knees crossing as the subject enters: in frame 0 one knee sits where both labels are
    predicted (the other is hidden); the voted label follows a tracklet that jumped from one knee
    to the other, the per-frame label (side from the lateral position) is right."""
    t_n = 6
    time_s = np.arange(t_n) / 30.0
    cen = np.full((t_n, 2, 2), np.nan)
    cen[:, 0] = np.column_stack([40.5 + 8.5 * np.arange(t_n), np.full(t_n, 258.0)])  # right knee
    cen[1:, 1] = np.column_stack([43.5 + 3.6 * np.arange(t_n - 1), np.full(t_n - 1, 259.0)])  # left knee
    cen[0, 0] = [41.0, 258.5]
    ok = np.isfinite(cen[..., 0])
    lab = np.tile(np.array([[0, 1]]), (t_n, 1))
    lab[0] = [-1, 0]  # voted: the lone knee of frame 0 is the left one
    hint = lab.copy()
    hint[0] = [0, -1]  # per-frame: it is the right one
    new = backtrack_labels(lab, cen, ok, time_s, start=2, hint=hint, change_cost=0.5)
    assert (new[0] == [0, -1]).all()
    without = backtrack_labels(lab, cen, ok, time_s, start=2)
    assert without[0, 1] == 0  # without the hint the nearer prediction wins


def test_entry_anchor_is_the_first_run_of_full_frames() -> None:
    lab = np.full((10, 4), -1)
    counts = [1, 2, 4, 2, 4, 4, 4, 3, 4, 4]
    for t, c in enumerate(counts):
        lab[t, :c] = np.arange(c)
    assert entry_anchor(lab, 3) == 4
    assert entry_anchor(lab, 1) == 2
    assert entry_anchor(np.full((5, 4), -1), 3) == 0


def test_backtrack_entry_gives_moved_labels_half_the_score() -> None:
    lab, cen, ok, time_s, slot = _entry_case()
    lab[:2, 2] = -1  # frames 0-1 hold fewer labels: the anchor is frame 3
    conf = np.where(lab >= 0, 0.9, 0.0)
    score = np.full(ok.shape, 0.8)
    new, nconf = backtrack_entry(lab, conf, lab, cen, ok, score, time_s, SubjectModel.Config())
    assert (new[:, :2] == slot[:, :2]).all()
    moved = (new != lab) & (new >= 0)
    assert moved.any() and np.allclose(nconf[moved], 0.4)
    assert np.allclose(nconf[3:], conf[3:])


def test_exit_tracking_fixes_the_exit_frames() -> None:
    """The entry case played backwards: the subject leaving the image, the last three frames wrong."""
    lab, cen, ok, time_s, slot = _entry_case()
    lab, cen, slot = lab[::-1].copy(), cen[::-1].copy(), slot[::-1]
    lab[-2:, 2] = -1  # the last frames hold fewer labels: the exit starts after frame 6
    score = np.ones(ok.shape)
    conf = np.where(lab >= 0, 1.0, 0.0)
    new, _ = backtrack_entry(lab, conf, lab, cen, ok, score, time_s, SubjectModel.Config(), exit_=True)
    assert (new[:, :2] == slot[:, :2]).all()
    entry, _ = backtrack_entry(lab, conf, lab, cen, ok, score, time_s, SubjectModel.Config())
    assert (entry[-3:, :2] != slot[-3:, :2]).any()  # the entry pass leaves the exit alone


_FOOT_MODEL = {"heights_m": {0: 1.43, 1: 0.93, 2: 0.70, 3: 0.49, 4: 0.062, 5: 0.043, 6: 0.034},
               "AH": 0.076, "AT": 0.146, "HT": 0.206, "KA": 0.433}


def test_a_marker_behind_the_ankle_is_not_the_toe() -> None:
    """The subject leaving the image: the far foot's toe is out of view, its heel (0.10 m behind the
    ankle, toe height) and ankle remain; version 1.2 called the heel the toe."""
    fc = np.array([[1.30, -0.14, 0.035],  # near-foot toe
                   [1.788, 0.014, 0.036],  # far-foot heel
                   [1.888, 0.009, 0.074]])  # far-foot ankle
    new, _ = label_feet(fc, _FOOT_MODEL, w_mid=-0.07, far_lateral_cost=0.5,
                        toe_behind_cost=SubjectModel.Config().toe_behind_cost)
    old, _ = label_feet(fc, _FOOT_MODEL, w_mid=-0.07, far_lateral_cost=0.5, toe_behind_cost=0.0)
    assert new.tolist() == [2, 4, 3]  # R_TOE, L_HEE, L_ANK
    assert old[1] == 5  # L_TOE


@pytest.fixture(scope="module")
def entering_walk(simulated_walk) -> dict:
    """A simulated healthy walk at 2.5 m (the subject enters the image in the first frames; seed
    and distance unlike the benchmark's), cleaned and detected. Seed 2 since simulator 4 (the foot
    leaves the floor moving forward): seed 7's walk labels its entry frames without errors even
    without backtracking (0 / 0), seed 2's has 3 errors in its first 5 frames without it."""
    return simulated_walk(pattern="healthy", seed=2, n_strides=2, camera={"distance_m": 2.5})


def _errors(tr: dict, **cfg) -> np.ndarray:
    m = SubjectModel(cfg).run(tr["ctx"], frames=tr["frames"], blobs=tr["blobs"], scene=tr["scene"])["markers"]
    c = np.asarray(m.centroid_px, np.float64)
    return (tr["vis"] & ~(np.linalg.norm(c - tr["px"], axis=-1) < 2.0)).sum(axis=1)


def test_entry_backtracking_labels_the_entry_frames_better(entering_walk) -> None:
    new = _errors(entering_walk)
    old = _errors(entering_walk, entry_backtrack=False)
    assert new[:5].sum() < old[:5].sum()
    assert new.sum() < old.sum()


def test_version_1_3_is_no_worse_than_1_2_on_a_simulated_walk(entering_walk) -> None:
    new = _errors(entering_walk)
    old = _errors(entering_walk, entry_backtrack=False, exit_track=False, toe_behind_cost=0.0)
    assert new.sum() < old.sum()


def test_version_1_2_is_reachable() -> None:
    assert SubjectModel.version == "1.37"  # 1.37: test_absent_heel.py; 1.36: test_lateral_smoothing.py; 1.35: test_label_run_cuts.py; 1.34: test_foot_plane_boundary.py; 1.33: test_exit_release.py, test_far_shoulder_plane.py; 1.32: test_exit_release.py; 1.31: test_border_feet.py; 1.30: test_extend_coast.py; 1.29: test_midline_drift.py; 1.28: test_reappear_majority.py; 1.27: test_far_shoulder_plane.py; 1.26: test_exit_release.py; 1.24-1.25: test_vote_tie_break.py; 1.23: test_relabel_image_track.py; 1.22: test_entry_hint_fallback.py; 1.21: test_floating_markers.py (wider retry); 1.20: test_short_track_check.py (backward pass); 1.18: test_foot_vote_evidence.py; 1.17: test_far_shoulder.py; 1.16: test_side_planes.py; 1.14: test_entry_keep.py; 1.13: test_short_track_check.py; 1.12: test_tracklet_reappear.py; 1.10-1.11: test_foot_label_planes.py, test_foot_heel_hidden.py; 1.4: the floor left out of the depth windows (test_floor_mask.py), 1.5-1.6: test_thigh_crossing.py
    new = SubjectModel.Config()
    assert (new.entry_backtrack, new.exit_track, new.toe_behind_cost) == (True, True, 1.0)
    SubjectModel.Config(entry_backtrack=False, exit_track=False, toe_behind_cost=0.0, floor_margin_m=0.0)  # version 1.2
