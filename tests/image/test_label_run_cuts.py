"""subject-model 1.35 (``tracklet_label_run_frames``): a tracklet is cut where the per-frame labeller
gives its candidates one label for a while and another afterwards, across a weak link: two markers
joined by one link (a hemiparetic trial's far femur, hidden, continued by the near femur reappearing
8 px from its path), whose majority vote gave the far femur the near femur's label for 8 frames."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.common.label_repair import label_run_cuts, tracklet_vote
from kinegait.stages.identify.subject_model import LABELS, SubjectModel

R_FEM, L_FEM = LABELS.index("R_FEM"), LABELS.index("L_FEM")
FPS = 30.0


def _walk(jump_px: float, n_a: int = 10, n_b: int = 14, relabel: int | None = None):
    """One candidate per frame: marker A (labelled L_FEM) moving +2.5 px a frame for ``n_a`` frames,
    then marker B (labelled R_FEM) from ``jump_px`` beyond A's predicted place on. Optionally frame
    ``relabel`` carries a one-frame labelling mistake. Returns cen (T, 1, 2), lab (T, 14), time_s."""
    t_n = n_a + n_b
    x = np.concatenate([250.0 + 2.5 * np.arange(n_a), 250.0 + 2.5 * np.arange(n_a, t_n) + jump_px])
    cen = np.stack([x, np.full(t_n, 232.0)], axis=-1)[:, None, :]
    lab = np.full((t_n, 14), -1, np.int64)
    lab[:n_a, L_FEM] = 0
    lab[n_a:, R_FEM] = 0
    if relabel is not None:
        lab[relabel] = -1
        lab[relabel, R_FEM if relabel < n_a else L_FEM] = 0
    return cen, lab, np.arange(t_n) / FPS


def test_weak_link_between_label_runs_is_cut() -> None:
    cen, lab, time_s = _walk(jump_px=7.0)
    tid = np.zeros((len(time_s), 1), np.int64)  # one tracklet, as the linker made it
    cuts = label_run_cuts(tid, cen, lab, time_s, gate_px=8.0, min_run=4, weak_frac=0.5)
    assert cuts.tolist() == [[10, 0, 0]]


@pytest.mark.parametrize(("jump_px", "n_a", "relabel"), [(3.0, 10, None), (7.0, 3, None), (7.0, 10, 5)])
def test_strong_links_short_runs_and_one_frame_mistakes_are_kept(jump_px: float, n_a: int, relabel: int | None) -> None:
    """A link within half the gate (one marker, relabelled by the labeller), a run shorter than
    ``min_run``, and a one-frame labelling mistake inside a run are not cut there."""
    cen, lab, time_s = _walk(jump_px, n_a=n_a, relabel=relabel)
    tid = np.zeros((len(time_s), 1), np.int64)
    cuts = label_run_cuts(tid, cen, lab, time_s, gate_px=8.0, min_run=4, weak_frac=0.5)
    assert [c for c in cuts.tolist() if c[0] != n_a or jump_px < 4] == []
    if jump_px < 4 or n_a < 4:
        assert cuts.tolist() == []


def test_vote_keeps_each_markers_label() -> None:
    """Through the vote: linked into one tracklet (7 px from the prediction, inside the 8 px gate),
    the longer run's label spread over the other marker (version 1.34); cut, each keeps its own."""
    cen, lab, time_s = _walk(jump_px=7.0)
    ok = np.ones(cen.shape[:2], bool)
    conf = (lab >= 0).astype(np.float64)
    score = np.ones(cen.shape[:2])
    for runs, a_label in ((0, R_FEM), (4, L_FEM)):
        cfg = SubjectModel.Config(tracklet_label_run_frames=runs)
        out, _, tid = tracklet_vote(lab, conf, cen, ok, score, time_s, cfg)
        assert (out[:10, a_label] == 0).all()  # marker A's frames
        assert (out[10:, R_FEM] == 0).all()  # marker B's frames keep the near femur
        if runs:
            assert tid[9, 0] != tid[10, 0]


def test_switch_restores_version_1_34() -> None:
    assert SubjectModel.Config().tracklet_label_run_frames == 4
    assert SubjectModel.Config(tracklet_label_run_frames=0).tracklet_label_run_frames == 0


def test_a_run_of_one_frame_never_predicts_from_another_tracklet() -> None:
    """With ``min_run`` 1 the run before a link can be one sample: the prediction must not take the
    sample before it from the previous tracklet (a smooth link was cut as weak)."""
    t_n = 13
    x = np.where(np.arange(t_n) < 6, 100.0 + 2.5 * np.arange(t_n), 250.0 + 2.5 * np.arange(t_n))
    cen = np.stack([x, np.full(t_n, 232.0)], axis=-1)[:, None, :]
    tid = np.where(np.arange(t_n) < 6, 0, 1)[:, None]  # tracklet 0 ends at frame 5, tracklet 1 starts at 6
    lab = np.full((t_n, 14), -1, np.int64)
    lab[:7, R_FEM] = 0  # frames 0-6 (tracklet 1's first frame included) R_FEM, then L_FEM
    lab[7:, L_FEM] = 0
    cuts = label_run_cuts(tid, cen, lab, np.arange(t_n) / FPS, gate_px=8.0, min_run=1, weak_frac=0.5)
    assert cuts.tolist() == []


def test_both_linking_directions_cut_the_same_link_with_two_markers_in_view() -> None:
    """Two candidates per frame, the pair's columns swapped at the link (the linker's candidate
    order is arbitrary): the backward tracklets are cut at the same link as the forward ones, so
    marker A keeps its own label in both votes."""
    cen, _, time_s = _walk(jump_px=7.0)
    t_n = len(time_s)
    other = np.stack([np.full(t_n, 100.0), np.full(t_n, 300.0)], axis=-1)[:, None, :]  # a still marker far off
    cen2 = np.concatenate([cen, other], axis=1)
    cen2[10:] = cen2[10:, ::-1]  # from the link on, the walking marker is candidate 1
    lab2 = np.full((t_n, 14), -1, np.int64)
    lab2[:10, L_FEM] = 0
    lab2[10:, R_FEM] = 1
    lab2[:, LABELS.index("R_SHO")] = np.where(np.arange(t_n) < 10, 1, 0)
    ok = np.ones(cen2.shape[:2], bool)
    cfg = SubjectModel.Config(tracklet_passes=2)
    out, _, _ = tracklet_vote(lab2, np.ones(lab2.shape), cen2, ok, np.ones(cen2.shape[:2]), time_s, cfg)
    assert (out[:10, L_FEM] == 0).all() and (out[10:, R_FEM] == 1).all()
