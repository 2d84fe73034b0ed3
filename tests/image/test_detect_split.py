"""Touching markers: one elongated blob split into two candidates (detect, kernel-cluster)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from kinegait.stages.detect.kernel_cluster import KernelCluster, detect_chunk, split_touching

from kinegait.trial import KINECT_V2_DEFAULT_INTRINSICS


def _discs(centres: list[tuple[float, float]], r: float, shape=(20, 24)) -> np.ndarray:
    img = np.zeros(shape, np.uint8)
    vv, uu = np.mgrid[:shape[0], :shape[1]]
    for cu, cv in centres:
        img[np.hypot(uu - cu, vv - cv) <= r] = 1
    return img


@pytest.mark.parametrize("r", [1.8, 2.5, 4.0])
def test_split_touching_recovers_two_centres(r: float) -> None:
    a, b = (8.0, 9.0), (8.0 + 2 * r - 0.5, 10.5)
    got = split_touching(_discs([a, b], r), 1.7)
    assert got is not None
    got = sorted(tuple(x) for x in got)
    assert np.linalg.norm(np.subtract(got[0], a)) < 1.0 and np.linalg.norm(np.subtract(got[1], b)) < 1.0
    assert split_touching(_discs([a], r), 1.7) is None  # a single disc is never split
    # contours of the drawn blob are what the detector sees
    assert len(cv2.findContours(_discs([a, b], r), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0]) == 1


def _frame(discs: list[tuple[float, float]], r: float, cut_u: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """IR (1, 60, 60) with bright marker discs, depth 0 on the markers and a wall behind them."""
    mask = _discs(discs, r, (60, 60)).astype(bool)
    if cut_u is not None:  # an occluding edge covers the marker right of cut_u
        mask[:, cut_u:] = False
    ir = np.where(mask, 60000, 1500).astype(np.uint16)[None]
    depth = np.where(mask, 0, 1140).astype(np.uint16)[None]
    return ir, depth


def test_detector_splits_touching_markers_but_not_a_covered_one() -> None:
    k = KINECT_V2_DEFAULT_INTRINSICS
    r = k.fx * 0.0125 / 1.14  # marker radius at the wall's depth, px
    cfg = KernelCluster.Config()
    ir, depth = _frame([(25.0, 30.0), (25.0 + 2 * r - 0.5, 31.0)], r)
    blobs, _ = detect_chunk(ir, depth, cfg, k, None, (0, 0, 60, 60))
    assert len(blobs[0]) == 2
    assert len(detect_chunk(ir, depth, cfg.model_copy(update={"split_elongation": 0.0}), k, None,
                            (0, 0, 60, 60))[0][0]) == 1
    # half of a marker hidden behind an edge: elongated, but its halves are too small to be markers
    ir, depth = _frame([(30.0, 30.0)], r, cut_u=31)
    assert split_touching((ir[0] > 30000).astype(np.uint8), 1.7) is not None
    blobs, _ = detect_chunk(ir, depth, cfg, k, None, (0, 0, 60, 60))
    assert len(blobs[0]) == 1


@pytest.fixture(scope="module")
def walk(simulated_walk) -> dict:
    """A simulated healthy walk at 2.6 m (seed unlike the benchmark's): the far ankle and heel
    markers touch in the image while the subject enters."""
    return simulated_walk(pattern="healthy", seed=3, n_strides=2, camera={"distance_m": 2.6})


def _recall(walk: dict, **cfg) -> float:
    blobs = KernelCluster(cfg).run(walk["ctx"], frames=walk["frames"], scene=walk["scene"])["blobs"]
    cen = np.asarray(blobs.centroid_px, np.float64)
    d = np.linalg.norm(walk["px"][:, :, None] - cen[:, None], axis=-1)
    d = np.where(np.isnan(d), np.inf, d).min(axis=2)
    return float((d[walk["vis"]] < 2.0).mean())


def test_splitting_touching_markers_raises_recall(walk) -> None:
    without, with_split = _recall(walk, split_elongation=0.0, split_area_ratio=0.0), _recall(walk)
    assert with_split >= without + 0.006
    assert with_split >= 0.99
    # each split alone (version 1.4's by area, the moment split by elongation) recovers them too
    assert _recall(walk, split_elongation=0.0) >= without + 0.006
    assert _recall(walk, split_area_ratio=0.0) >= without + 0.006
