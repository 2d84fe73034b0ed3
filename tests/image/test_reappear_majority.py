"""Subject-model 1.28: step 4d's vanished tracklet is known by the label most of its frames carry
(reappear_cuts y_label "majority"), not by its last frame's per-frame label ("last", 1.12-1.27)."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.common.label_repair import reappear_cuts
from kinegait.stages.identify.subject_model import LABELS, SubjectModel

R_FEM, L_FEM = LABELS.index("R_FEM"), LABELS.index("L_FEM")


def _hidden_far_femur(last_label: int, x_labels: tuple[int, int, int]) -> tuple[np.ndarray, ...]:
    """Candidate 0 (the far femur, tracklet 0) moves 2 px/frame in frames 0-5 and is hidden from
    frame 6; its per-frame label is L_FEM in frames 0-4 and ``last_label`` in frame 5. Candidate 1
    (tracklet 1) appears in frame 6 just ahead of it and reaches the far femur's predicted place
    (u = 26 px) in frame 8, per-frame labelled ``x_labels`` in frames 6, 7, 8. Returns tid, cen,
    lab, time_s."""
    t_n = 10
    time_s = np.arange(t_n) / 30.0
    cen = np.full((t_n, 2, 2), np.nan)
    cen[:6, 0, 0] = 10.0 + 2.0 * np.arange(6)
    cen[6:, 1, 0] = 22.0 + 2.0 * np.arange(4)
    cen[..., 1] = np.where(np.isfinite(cen[..., 0]), 250.0, np.nan)
    tid = np.where(np.isfinite(cen[..., 0]), np.array([0, 1])[None, :], -1)
    lab = np.full((t_n, 14), -1, np.int64)
    lab[:5, L_FEM] = 0
    lab[5, last_label] = 0
    for t, j in zip((6, 7, 8), x_labels, strict=True):
        lab[t, j] = 1
    return tid, cen, lab, time_s


def test_a_one_frame_mistake_at_the_end_does_not_cut() -> None:
    # the s06 render: the far femur called R_FEM in its last frame before hidden; the near femur
    # reappearing there, labelled L_FEM per frame in frames 6-7 and rightly R_FEM in frame 8
    tid, cen, lab, time_s = _hidden_far_femur(R_FEM, (L_FEM, L_FEM, R_FEM))
    assert reappear_cuts(tid, cen, lab, time_s, 8.0, 3, y_label="last").tolist() == [[8, 1, 1]]
    assert reappear_cuts(tid, cen, lab, time_s, 8.0, 3, y_label="majority").shape == (0, 3)


def test_a_one_frame_mistake_at_the_end_no_longer_hides_a_reappearance() -> None:
    # the far femur called R_FEM in its last frame; candidate 1's tracklet (R_FEM per frame in frames
    # 6-7) takes the far femur reappearing in frame 8, labelled L_FEM there: cut with "majority" only
    tid, cen, lab, time_s = _hidden_far_femur(R_FEM, (R_FEM, R_FEM, L_FEM))
    assert reappear_cuts(tid, cen, lab, time_s, 8.0, 3, y_label="last").shape == (0, 3)
    assert reappear_cuts(tid, cen, lab, time_s, 8.0, 3, y_label="majority").tolist() == [[8, 1, 1]]
    # without the mistake both agree
    tid, cen, lab, time_s = _hidden_far_femur(L_FEM, (R_FEM, R_FEM, L_FEM))
    for y_label in ("last", "majority"):
        assert reappear_cuts(tid, cen, lab, time_s, 8.0, 3, y_label=y_label).tolist() == [[8, 1, 1]]


def test_config_and_bad_value() -> None:
    assert SubjectModel.Config().tracklet_reappear_label == "majority"
    tid, cen, lab, time_s = _hidden_far_femur(L_FEM, (R_FEM, R_FEM, L_FEM))
    with pytest.raises(ValueError, match="y_label"):
        reappear_cuts(tid, cen, lab, time_s, 8.0, 3, y_label="first")
