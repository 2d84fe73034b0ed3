"""subject-model 1.5: at hip / femur height the labelling sees the ring median, not the far window
(``thigh_labelling_depth``): where the thighs overlap in the image, the far window of each femur
marker reaches the other thigh."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.common.depth_restore import histogram_depths, ring_median_depth
from kinegait.stages.identify.subject_model import LABELS, SubjectModel

FEMURS = [LABELS.index("R_FEM"), LABELS.index("L_FEM")]


def test_the_far_window_of_a_near_thigh_marker_reaches_the_far_thigh() -> None:
    """A femur marker on the near thigh (Z = 2.60 m) near its silhouette: a quarter of the window
    is the far thigh, 140 mm behind. T1 = Max(D1) takes the far thigh; the ring median does not."""
    rng = np.random.default_rng(0)
    n = 13 * 13
    near_thigh = 2600.0 + rng.normal(0, 3, n)
    far_thigh = 2740.0 + rng.normal(0, 3, n)
    vals = np.where(np.arange(n) % 4 == 0, far_thigh, near_thigh)[None]
    rel = rng.uniform(0.2, 1.0, (1, n))
    _near, far, _dom = histogram_depths(vals, rel, near_quantile=0.1)
    assert far[0] > 2700  # the far window: the far thigh's depth
    assert ring_median_depth(vals)[0] == pytest.approx(2600, abs=10)


@pytest.fixture(scope="module")
def crossing_walk(simulated_walk) -> dict:
    """A 1.66 m subject walking at 2.75 m (the 40-trial cohort's S05_T03 spec, seed 402): in the third
    stride the thighs overlap in the image and version 1.4 swapped the femur labels for 4 frames."""
    return simulated_walk(pattern="healthy", seed=402, n_strides=3, anthropometry={"height_m": 1.6637},
                          camera={"distance_m": 2.75})


def _wrong(tr: dict, **cfg) -> np.ndarray:
    m = SubjectModel(cfg).run(tr["ctx"], frames=tr["frames"], blobs=tr["blobs"], scene=tr["scene"])["markers"]
    c = np.asarray(m.centroid_px, np.float64)
    return tr["vis"] & ~(np.linalg.norm(c - tr["px"], axis=-1) < 2.0)  # (T, 14) visible, not labelled right


def test_crossing_thighs_keep_their_femur_labels(crossing_walk) -> None:
    tr = crossing_walk
    px = tr["px"]
    overlap = (np.linalg.norm(px[:, FEMURS[0]] - px[:, FEMURS[1]], axis=-1) < 12.0) & tr["vis"][:, FEMURS].all(axis=1)
    assert overlap.sum() >= 5  # the case: both femur markers in view, within 12 px of each other
    old = _wrong(tr, thigh_labelling_depth="far-window")  # version 1.4
    new = _wrong(tr)
    assert old[overlap][:, FEMURS].sum() >= 6  # version 1.4: 8 of the 32 femur marker-frames wrong
    assert new[overlap][:, FEMURS].sum() <= 1  # version 1.5: 1
    assert new[:, FEMURS].sum() < old[:, FEMURS].sum()
    assert new.sum() < old.sum()


def test_femur_positions_stay_on_their_own_thigh(crossing_walk) -> None:
    """The femur markers the far window placed on the other thigh (~150 mm off in depth) take the ring
    median (far_window_max_dev_mm, version 1.5; 0 = version 1.4)."""
    tr = crossing_walk
    far = {}
    for dev in (0.0, SubjectModel.Config().far_window_max_dev_mm):
        m = SubjectModel({"far_window_max_dev_mm": dev}).run(tr["ctx"], frames=tr["frames"], blobs=tr["blobs"],
                                                             scene=tr["scene"])["markers"]
        c = np.asarray(m.centroid_px, np.float64)[:, FEMURS]
        right = np.linalg.norm(c - tr["px"][:, FEMURS], axis=-1) < 2.0
        err_mm = 1000 * np.abs(np.asarray(m.position_m)[:, FEMURS, 2] - tr["pos"][:, FEMURS, 2])[right]
        far[dev] = int((err_mm > 50).sum())
    # version 1.4: 24 marker-frames more than 50 mm off in depth (8 on simulator 3's walk: toe rocker)
    assert far[0.0] >= 5
    assert far[SubjectModel.Config().far_window_max_dev_mm] <= 1  # version 1.5: 1


def test_version_1_4_is_reachable() -> None:
    assert SubjectModel.version == "1.37"
    new = SubjectModel.Config()
    assert (new.thigh_labelling_depth, new.far_window_max_dev_mm) == ("ring-median", 50.0)
    SubjectModel.Config(thigh_labelling_depth="far-window", far_window_max_dev_mm=0.0)  # version 1.4


def test_thigh_wand_markers_keep_the_far_window(simulated_walk, realgait_dir) -> None:
    """Version 1.6: the ring median replaces the far window only where it lies in the walkway. A
    marker on a thigh wand (the codamotion trial's) has mostly background around it, 0.6-1 m
    behind; version 1.5 placed both femur markers there (median depth errors 602 / 1036 mm)."""
    motion = realgait_dir / "c3dorg" / "s00_codamotion_gaitwands_1997.npz"
    if not motion.is_file():
        pytest.skip(f"{motion} not found")
    tr = simulated_walk(motion=str(motion), seed=3)
    m = SubjectModel().run(tr["ctx"], frames=tr["frames"], blobs=tr["blobs"], scene=tr["scene"])["markers"]
    c = np.asarray(m.centroid_px, np.float64)[:, FEMURS]
    right = np.linalg.norm(c - tr["px"][:, FEMURS], axis=-1) < 2.0
    err_mm = 1000 * (np.asarray(m.position_m)[:, FEMURS, 2] - tr["pos"][:, FEMURS, 2])
    for k in range(2):
        assert right[:, k].sum() > 20
        assert abs(np.median(err_mm[right[:, k], k])) < 100, LABELS[FEMURS[k]]
