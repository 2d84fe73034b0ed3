"""benchmarks/image_quality.py: every labelling error gets one class and one place."""

from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

from image_quality import ERROR_CLASSES, label_error_classes


def _case() -> tuple[SimpleNamespace, SimpleNamespace, dict, np.ndarray, np.ndarray]:
    """Frame 0 with 14 visible markers 20 px apart; the labels and detections of 7 error cases."""
    tp = np.stack([np.arange(14) * 20.0 + 10.0, np.full(14, 100.0)], axis=1)[None].repeat(4, axis=0)
    tp[0, 13] = tp[0, 12] + (1.0, 0.0)  # markers 12 and 13 in one blob
    tp[0, 11] = tp[0, 10] + (5.0, 0.0)  # markers 10 and 11 merged out of the detector's reach
    truth = {"marker_px": tp, "visibility": np.zeros((4, 14), np.int8)}
    lab = tp.copy()
    cen = np.full((4, 16, 2), np.nan)
    cen[:, :14] = tp
    lab[0, [0, 1]] = tp[0, [1, 0]]  # 0 and 1 swapped: two "swap" errors
    lab[0, 2] = tp[0, 2] + (6.0, 0.0)  # on no marker
    lab[0, 3] = np.nan  # its candidate free
    lab[0, 4] = np.nan
    lab[0, 5] = tp[0, 4]  # 5 took 4's candidate: 5 is a swap, 4 is "taken"
    lab[0, 12] = np.nan  # the shared blob of 12 and 13 carries 13's label
    cen[0, 12] = np.nan
    cen[0, 13] = tp[0, 12] + (0.5, 0.0)
    lab[0, 13] = cen[0, 13]
    lab[0, [10, 11]] = np.nan
    cen[0, [10, 11]] = np.nan
    lab[0, 9] = np.nan  # not detected, nothing near
    cen[0, 9] = np.nan
    err = np.linalg.norm(lab - tp, axis=-1)
    correct = err < 2.0
    in_roi = np.ones((4, 14), bool)
    in_roi[0, :2] = False  # the swap happens at the entry
    return SimpleNamespace(centroid_px=lab), SimpleNamespace(centroid_px=cen), truth, in_roi, correct


def test_every_error_is_classified_once() -> None:
    m, blobs, truth, in_roi, correct = _case()
    out = label_error_classes(m, blobs, truth, in_roi, correct)
    cls = out["label_error_classes"]
    assert set(cls) == set(ERROR_CLASSES)
    assert cls == {"swap": 3, "off_marker": 1, "merged_blob": 1, "taken": 1, "unlabelled_candidate": 1,
                   "missed_merged": 2, "missed": 1}
    assert sum(cls.values()) == int((~correct).sum())
    assert out["label_error_phases"] == {"entry": 2, "walkway": 8, "exit": 0}


def test_no_errors_no_counts() -> None:
    _m, blobs, truth, in_roi, _ = _case()
    perfect = SimpleNamespace(centroid_px=truth["marker_px"].copy())
    out = label_error_classes(perfect, blobs, truth, in_roi, np.ones((4, 14), bool))
    assert sum(out["label_error_classes"].values()) == 0


def test_labelled_distractors_exclude_markers_in_front_of_them() -> None:
    """A label near a reflector's pixel counts as a labelled distractor only when it sits on no
    visible marker (a marker passing in front of the reflector it hides is the marker)."""
    from image_quality import labelling_metrics

    t_n = 3
    tp = np.stack([np.arange(14) * 20.0 + 10.0, np.full(14, 100.0)], axis=1)[None].repeat(t_n, axis=0)
    truth = {"marker_px": tp, "visibility": np.zeros((t_n, 14), np.int8),
             "marker_position_m": np.zeros((t_n, 14, 3)), "distractor_px": np.array([[tp[0, 3, 0] + 2.5, 100.0]]),
             "distractor_position_m": np.zeros((1, 3))}
    lab = tp.copy()
    lab[2, 5] = truth["distractor_px"][0]  # frame 2: label 5 on the reflector itself
    m = SimpleNamespace(centroid_px=lab, position_m=np.zeros((t_n, 14, 3)), valid=np.ones(t_n, bool))
    out = labelling_metrics(m, truth, np.ones((t_n, 14), bool))
    # marker 3 sits 2.5 px from the reflector in every frame and is labelled correctly: not counted
    assert out["labelled_distractor_instances"] == 1


def test_a_label_on_a_hidden_markers_projection_is_not_a_swap() -> None:
    """label_swaps counts labels sitting on another *visible* marker (a hidden marker's projection
    lies on whatever hides it)."""
    from image_quality import labelling_metrics

    t_n = 2
    tp = np.stack([np.arange(14) * 20.0 + 10.0, np.full(14, 100.0)], axis=1)[None].repeat(t_n, axis=0)
    vis = np.zeros((t_n, 14), np.int8)
    vis[:, 6] = 1  # marker 6 hidden in both frames
    truth = {"marker_px": tp, "visibility": vis, "marker_position_m": np.zeros((t_n, 14, 3)),
             "distractor_px": np.zeros((0, 2)), "distractor_position_m": np.zeros((0, 3))}
    lab = tp.copy()
    lab[:, 7] = tp[:, 6]  # label 7 on hidden marker 6's projection: wrong, not a swap
    lab[1, 9] = tp[1, 8]  # frame 1: label 9 on visible marker 8: a swap
    m = SimpleNamespace(centroid_px=lab, position_m=np.zeros((t_n, 14, 3)), valid=np.ones(t_n, bool))
    out = labelling_metrics(m, truth, np.ones((t_n, 14), bool))
    assert out["label_swaps"] == 1
