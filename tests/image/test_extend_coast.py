"""Subject-model 1.30: extend_labels carries a label over frames where its marker was hidden
(``coast``, Config ``extend_coast_frames``)."""

from __future__ import annotations

import numpy as np
from kinegait.stages.common.tracklets import extend_labels
from kinegait.stages.identify.subject_model import LABELS, SubjectModel

R_KNE, L_KNE = LABELS.index("R_KNE"), LABELS.index("L_KNE")


def _knee_behind_thigh(hidden: tuple[int, ...]) -> tuple[np.ndarray, ...]:
    """Two knees moving right in the image, 5 px/frame, 12 px apart; the far knee (candidate 1) is
    hidden in the frames ``hidden`` and left unlabelled in the frame after them (it reappears there,
    restored on the near thigh) and later. Returns lab, cen, ok, time_s."""
    t_n = 8
    t = np.arange(t_n, dtype=np.float64)
    cen = np.zeros((t_n, 2, 2))
    cen[:, 0] = np.column_stack([110.0 + 5.0 * t, np.full(t_n, 258.0)])
    cen[:, 1] = np.column_stack([98.0 + 5.0 * t, np.full(t_n, 253.0)])
    cen[list(hidden), 1] = np.nan
    ok = np.isfinite(cen[..., 0])
    lab = np.full((t_n, 14), -1, np.int64)
    lab[:, R_KNE] = 0
    lab[ok[:, 1], L_KNE] = 1
    lab[max(hidden) + 1:, L_KNE] = -1
    return lab, cen, ok, np.arange(t_n) / 30.0


def test_a_knee_hidden_for_one_frame_gets_its_label_back() -> None:
    lab, cen, ok, time_s = _knee_behind_thigh((3,))
    old = extend_labels(lab, cen, ok, time_s)
    assert old[4, L_KNE] == -1  # version 1.29: frame 3 breaks the label's track
    new = extend_labels(lab, cen, ok, time_s, coast=1)
    assert new[4, L_KNE] == 1
    assert (new[:, R_KNE] == 0).all() and new[3, L_KNE] == -1


def test_a_longer_gap_needs_a_longer_coast() -> None:
    lab, cen, ok, time_s = _knee_behind_thigh((3, 4))
    assert extend_labels(lab, cen, ok, time_s, coast=1)[5, L_KNE] == -1
    assert extend_labels(lab, cen, ok, time_s, coast=2)[5, L_KNE] == 1


def test_an_ambiguous_reappearance_is_not_labelled() -> None:
    # a second free candidate as near the prediction: no label, as for a one-frame break
    lab, cen, ok, time_s = _knee_behind_thigh((3,))
    cen = np.concatenate([cen, cen[:, 1:2] + np.array([0.0, 1.5])], axis=1)
    cen[:4, 2] = np.nan
    ok = np.isfinite(cen[..., 0])
    assert extend_labels(lab, cen, ok, time_s, coast=1)[4, L_KNE] == -1
    assert SubjectModel.Config().extend_coast_frames == 1
