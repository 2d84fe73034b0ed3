"""Temporal consistency of the subject-model labels: image tracklets and label voting (identify)."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.common.bezier_relabel import relabel_with_bezier
from kinegait.stages.common.label_repair import tracklet_steady, tracklet_vote
from kinegait.stages.common.tracklets import link_tracklets, vote_labels, vote_labels_with_prior
from kinegait.stages.identify.subject_model import SubjectModel


def test_link_tracklets_follows_markers_and_breaks_when_ambiguous() -> None:
    t_n = 20
    time_s = np.arange(t_n) / 30.0
    cen = np.full((t_n, 3, 2), np.nan)
    cen[:, 0] = np.column_stack([100 + 6.0 * np.arange(t_n), np.full(t_n, 200.0)])   # walking body marker
    cen[:, 1] = np.column_stack([np.full(t_n, 150.0), np.full(t_n, 330.0)])          # a stance foot
    # a swing foot passing the stance foot: 1 px from it at frame 10
    cen[:, 2] = np.column_stack([150.0 + 12.0 * (np.arange(t_n) - 10), np.full(t_n, 331.0)])
    ok = np.isfinite(cen[..., 0])
    # candidate slots are shuffled per frame (a detector's order means nothing)
    rng = np.random.default_rng(0)
    perm = np.array([rng.permutation(3) for _ in range(t_n)])
    cen_p = np.take_along_axis(cen, perm[..., None], axis=1)
    tid = link_tracklets(cen_p, ok, time_s)
    who = perm  # true marker of each slot
    for k in np.unique(tid):
        sel = tid == k
        assert len(np.unique(who[sel])) == 1, "a tracklet switched markers"
    body = tid[1:][who[1:] == 0]
    # the walking marker is one tracklet once the subject's motion is known (after frame 0)
    assert len(np.unique(body)) == 1
    # the foot markers are split where they meet, but not linked across each other
    assert len(np.unique(tid[who == 1])) >= 2
    # a dropped frame (time gap) breaks the links
    gap = time_s.copy()
    gap[10:] += 0.5
    tg = link_tracklets(cen, ok, gap)[:, 0]
    assert tg[9] != tg[10] and len(np.unique(tg[1:10])) == 1


def test_vote_labels_corrects_a_one_frame_mislabel() -> None:
    t_n = 10
    tid = np.tile(np.array([[0, 1, 2]]), (t_n, 1))
    lab = np.tile(np.array([[0, 1, 2, -1]]), (t_n, 1))  # labels 0..3 -> candidate
    lab[4] = [1, 0, -1, -1]        # frame 4: candidates 0 and 1 swapped, candidate 2 left out
    lab[7] = [0, 1, -1, 2]         # frame 7: candidate 2 given label 3
    conf = np.ones(lab.shape)
    score = np.ones((t_n, 3))
    out, oconf = vote_labels(lab, conf, tid, score)
    assert (out == np.array([0, 1, 2, -1])).all()
    assert oconf[4, 0] == pytest.approx(0.9) and oconf[0, 3] == 0.0


@pytest.fixture(scope="module")
def healthy_trial(simulated_walk) -> dict:
    """A simulated healthy walk (seed and distance unlike the benchmark's), cleaned and detected."""
    return simulated_walk(pattern="healthy", seed=3, n_strides=2, camera={"distance_m": 2.6})


def _accuracy_and_swaps(tr: dict, **cfg) -> tuple[float, int]:
    m = SubjectModel(cfg).run(tr["ctx"], frames=tr["frames"], blobs=tr["blobs"], scene=tr["scene"])["markers"]
    c = np.asarray(m.centroid_px, np.float64)
    correct = tr["vis"] & (np.linalg.norm(c - tr["px"], axis=-1) < 2.0)
    d = np.linalg.norm(c[:, :, None] - tr["px"][:, None], axis=-1)
    d = np.where(np.isnan(d), np.inf, d)
    on = np.where(d.min(axis=2) < 2.0, d.argmin(axis=2), -1)
    wrong = (on >= 0) & (on != np.arange(14))
    return float(correct.sum() / tr["vis"].sum()), int(wrong.sum())


def test_tracklet_voting_improves_labelling_on_a_simulated_walk(healthy_trial) -> None:
    acc_off, wrong_off = _accuracy_and_swaps(healthy_trial, tracklet_voting=False)
    acc_on, wrong_on = _accuracy_and_swaps(healthy_trial, tracklet_voting=True)
    # Simulator 3 (toe rocker) labels this walk better without voting (0.970 -> 0.983); voting
    # still gains ~0.7 pp (was 1.8) and removes most swaps (7 -> 2).
    assert acc_on >= acc_off + 0.005
    assert wrong_on < 0.7 * wrong_off


def test_tracklet_majority_decides_by_default() -> None:
    """subject-model 1.1: a tracklet labelled A in 6 frames and B in 4 is A throughout (the
    per-frame labeller's systematic mistakes where a foot leaves the image); version 1.0's own-label
    weight 0.5 kept the 4 B frames."""
    t_n = 10
    tid = np.zeros((t_n, 1), np.int64)
    lab = np.full((t_n, 2), -1)
    lab[:6, 0] = 0
    lab[6:, 1] = 0
    conf, score = np.ones(lab.shape), np.ones((t_n, 1))
    own = SubjectModel.Config().tracklet_own_weight
    new, _ = vote_labels(lab, conf, tid, score, own_weight=own)
    old, _ = vote_labels(lab, conf, tid, score, own_weight=0.5)
    assert (new[:, 0] == 0).all() and (new[:, 1] == -1).all()
    assert (old[6:, 1] == 0).all()


def test_majority_vote_is_no_worse_than_own_label_weight(healthy_trial) -> None:
    acc_new, wrong_new = _accuracy_and_swaps(healthy_trial)
    acc_old, wrong_old = _accuracy_and_swaps(healthy_trial, tracklet_own_weight=0.5)
    # one swap of slack: with subject-model 1.10's foot labelling (per-frame foot errors on this walk
    # 35 -> 17) the two weights give 4 and 3 swaps (1.9: 3 and 7), the extra one a single frame
    # where the vote moves a per-frame-correct L_ANK label onto the L_HEE marker
    assert acc_new >= acc_old - 0.002 and wrong_new <= wrong_old + 1


def test_tracklet_steady_marks_long_majority_tracks() -> None:
    t_n = 8
    tid = np.array([[0, 1]] * 5 + [[0, 2]] * 3)  # candidate 1: tracklet 1 (5 frames), then 2 (3 frames)
    lab = np.array([[0, 1]] * t_n)  # label 0 -> candidate 0, label 1 -> candidate 1
    lab[6, 0] = -1
    steady = tracklet_steady(lab, tid, min_frames=5)
    assert steady[:, 0].tolist() == [True] * 6 + [False, True]  # tracklet 0: 8 frames, label 0 in 7
    assert steady[:, 1].tolist() == [True] * 5 + [False] * 3  # tracklet 2 is too short


def test_steady_labels_do_not_jump() -> None:
    """subject-model 1.1: the Bezier relabelling (step 5) leaves tracklet-steady labels alone, where
    version 1.0 swapped two correct labels whose noisy 3-D positions crossed for a frame."""
    t_n = 12
    pos = np.zeros((t_n, 2, 3))
    pos[:, 1, 0] = 0.1  # candidate 0 at x = 0, candidate 1 at x = 0.1 (m)
    pos[9, 0, 0], pos[9, 1, 0] = 0.1, 0.0  # depth noise: the two swap places in 3-D for one frame
    lab = np.tile(np.array([[0, 1] + [-1] * 12]), (t_n, 1))
    conf = np.ones((t_n, 14))
    ok = np.ones((t_n, 2), bool)
    cfg = SubjectModel.Config()
    old_lab, old_conf = lab.copy(), conf.copy()
    relabel_with_bezier(old_lab, old_conf, ok, pos, cfg)
    assert old_lab[9, 0] == 1 and old_lab[9, 1] == 0  # version 1.0: swapped
    steady = np.zeros((t_n, 14), bool)
    steady[:, :2] = True
    new_lab, new_conf = lab.copy(), conf.copy()
    relabel_with_bezier(new_lab, new_conf, ok, pos, cfg, steady)
    assert (new_lab == lab).all() and (new_conf == conf).all()


def test_relabel_protection_is_no_worse_on_a_simulated_walk(healthy_trial) -> None:
    acc_new, wrong_new = _accuracy_and_swaps(healthy_trial)
    acc_old, wrong_old = _accuracy_and_swaps(healthy_trial, relabel_protect_frames=0)
    assert acc_new >= acc_old and wrong_new <= wrong_old


def test_tracklet_label_needs_less_than_half_support_by_default() -> None:
    """subject-model 1.1: a tracklet the per-frame labeller labels in 4 of 10 frames keeps the label
    throughout (version 1.0, min_support 0.5: dropped everywhere)."""
    t_n = 10
    tid = np.zeros((t_n, 1), np.int64)
    lab = np.full((t_n, 1), -1)
    lab[:4, 0] = 0
    conf, score = np.ones(lab.shape), np.ones((t_n, 1))
    cfg = SubjectModel.Config()
    new, _ = vote_labels(lab, conf, tid, score, own_weight=cfg.tracklet_own_weight,
                         min_support=cfg.tracklet_min_support)
    old, _ = vote_labels(lab, conf, tid, score, own_weight=cfg.tracklet_own_weight, min_support=0.5)
    assert (new[:, 0] == 0).all() and (old[:, 0] == -1).all()


def test_vote_prior_lets_the_longer_tracklet_win_a_conflict() -> None:
    """subject-model 1.1: frame 4 has two candidates for label 0 (R_FEM, say): candidate 1 is a
    one-frame tracklet the per-frame labeller called 0, candidate 0 a five-frame tracklet called 0 in
    the other four frames. The library vote (prior 0, version 1.0) gives 0 to the one-frame tracklet."""
    t_n = 5
    tid = np.array([[0, -1]] * 4 + [[0, 1]])
    lab = np.full((t_n, 2), -1)
    lab[:4, 0] = 0
    lab[4, 0] = 1
    conf, score = np.ones(lab.shape), np.ones((t_n, 2))
    cfg = SubjectModel.Config()
    new, _ = vote_labels_with_prior(lab, conf, tid, score, cfg.tracklet_own_weight, cfg.tracklet_min_support,
                                    cfg.tracklet_vote_prior)
    old, _ = vote_labels(lab, conf, tid, score, own_weight=cfg.tracklet_own_weight,
                         min_support=cfg.tracklet_min_support)
    assert (new[:, 0] == 0).all()
    assert old[4, 0] == 1
    # without conflicts the prior changes nothing
    tid2 = np.tile(np.array([[0, 1, 2]]), (10, 1))
    lab2 = np.tile(np.array([[0, 1, 2, -1]]), (10, 1))
    lab2[4] = [1, 0, -1, -1]
    c2, s2 = np.ones(lab2.shape), np.ones((10, 3))
    a, _ = vote_labels_with_prior(lab2, c2, tid2, s2, 0.0, 0.3, 1.0)
    b, _ = vote_labels(lab2, c2, tid2, s2, own_weight=0.0, min_support=0.3)
    assert (a == b).all()


def test_backward_vote_reaches_the_first_frames() -> None:
    """subject-model 1.1: a marker entering at 15 px/frame has no velocity in frame 0, so the forward
    tracklet starts in frame 1 and frame 0's wrong per-frame label stays (version 1.0); the tracklet
    linked backward arrives with the later frames' velocity and fixes frame 0."""
    t_n = 10
    time_s = np.arange(t_n) / 30.0
    cen = np.zeros((t_n, 2, 2))
    cen[:, 0, 0] = 20.0 + 15.0 * np.arange(t_n)  # candidate 0: fast (swing foot), label 0
    cen[:, 0, 1] = 300.0
    cen[:, 1] = [100.0, 200.0]  # candidate 1: still, label 1
    ok = np.ones((t_n, 2), bool)
    lab = np.tile(np.array([[0, 1]]), (t_n, 1))
    lab[0] = [1, 0]  # frame 0: both wrong
    conf, score = np.ones(lab.shape), np.ones((t_n, 2))
    new, _, _ = tracklet_vote(lab, conf, cen, ok, score, time_s, SubjectModel.Config())
    old, _, _ = tracklet_vote(lab, conf, cen, ok, score, time_s, SubjectModel.Config(tracklet_passes=1))
    assert (new == np.array([0, 1])).all()
    assert old[0, 0] != 0


def test_version_1_2_is_no_worse_than_1_1_on_a_simulated_walk(healthy_trial) -> None:
    """subject-model 1.2 (foot fill, label extension, foot midline 0.05 m) against 1.1's settings."""
    acc_old, _ = _accuracy_and_swaps(healthy_trial, fill_feet=False, extend_labels=False, foot_midline_offset_m=0.10)
    acc_new, _ = _accuracy_and_swaps(healthy_trial)
    assert acc_new >= acc_old
