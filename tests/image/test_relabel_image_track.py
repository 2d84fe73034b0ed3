"""Subject-model 1.23: step 5 (Bezier relabelling) leaves labels that follow their image track."""

from __future__ import annotations

import numpy as np
from kinegait.stages.common.bezier_relabel import on_image_track, relabel_with_bezier
from kinegait.stages.identify.subject_model import SubjectModel


def _two_markers(sep_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Two still markers ``sep_px`` apart in the image whose restored 3-D points (0.1 m apart) trade
    places in frame 9 (each restored on the other's surface): labels 0 and 1 on candidates 0 and 1,
    on tracklets too short for the 1.1 protection (no ``steady``)."""
    t_n = 12
    pos = np.zeros((t_n, 2, 3))
    pos[:, 1, 0] = 0.1
    pos[9, 0, 0], pos[9, 1, 0] = 0.1, 0.0
    cen = np.zeros((t_n, 2, 2))
    cen[:, 0] = (200.0, 300.0)
    cen[:, 1] = (200.0 + sep_px, 300.0)
    lab = np.tile(np.array([[0, 1] + [-1] * 12]), (t_n, 1))
    time_s = np.arange(t_n) / 30.0
    return pos, cen, lab, np.ones((t_n, 2), bool), time_s


def test_labels_on_their_image_track_do_not_jump() -> None:
    pos, cen, lab, ok, time_s = _two_markers(sep_px=10.0)
    conf = np.ones((lab.shape[0], 14))
    old = lab.copy()
    relabel_with_bezier(old, conf.copy(), ok, pos, SubjectModel.Config(relabel_image_gate_px=0.0), None, cen, time_s)
    assert old[9, 0] == 1 and old[9, 1] == 0  # version 1.22: the 3-D jump swapped two correct labels
    new, new_conf = lab.copy(), conf.copy()
    relabel_with_bezier(new, new_conf, ok, pos, SubjectModel.Config(), None, cen, time_s)
    assert (new == lab).all() and (new_conf == conf).all()


def test_coinciding_markers_are_left_to_the_3d_track() -> None:
    # 2 px apart: each candidate lies within the gate of both labels' predictions, so the image does
    # not tell the markers apart and the 3-D track decides as in version 1.22
    pos, cen, lab, ok, time_s = _two_markers(sep_px=2.0)
    new = lab.copy()
    relabel_with_bezier(new, np.ones((lab.shape[0], 14)), ok, pos, SubjectModel.Config(), None, cen, time_s)
    assert new[9, 0] == 1 and new[9, 1] == 0


def test_on_image_track_needs_the_two_frames_before() -> None:
    t_n = 4
    cen = np.zeros((t_n, 3, 2))
    cen[:, 0] = np.column_stack([100.0 + 10.0 * np.arange(t_n), np.full(t_n, 300.0)])  # moving 10 px a frame
    cen[:, 1] = (300.0, 300.0)
    cen[:, 2] = (130.0, 310.0)  # 10 px off label 0's prediction in frame 3
    time_s = np.arange(t_n) / 30.0
    lab = np.array([[0, 1], [0, 1], [0, 1], [0, 1]])
    assert on_image_track(lab, cen, time_s, 3, 4.0).tolist() == [True, True]
    lab_off = lab.copy()
    lab_off[3, 0] = 2
    assert on_image_track(lab_off, cen, time_s, 3, 4.0).tolist() == [False, True]
    lab_gap = lab.copy()
    lab_gap[1, 0] = -1  # label 0 missing in frame t - 2: no prediction
    assert on_image_track(lab_gap, cen, time_s, 3, 4.0).tolist() == [False, True]
    assert not on_image_track(lab, cen, time_s, 1, 4.0).any()  # fewer than two frames before
    gap_s = time_s.copy()
    gap_s[3:] += 0.2  # a dropped stretch: frames too far apart to predict
    assert not on_image_track(lab, cen, gap_s, 3, 4.0).any()
