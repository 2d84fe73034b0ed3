"""kernel-cluster 1.4: markers merged in one blob split by its area (3d), markers in front of a
static reflector kept (4c); 1.5: a floating (wand) marker judged at its limb's depth for the split."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.detect.kernel_cluster import KernelCluster, detect_chunk, split_kmeans, split_touching
from pydantic import ValidationError

from kinegait.artifacts import Frames
from kinegait.stage import StageContext
from kinegait.trial import KINECT_V2_DEFAULT_INTRINSICS

K = KINECT_V2_DEFAULT_INTRINSICS
DEPTH_MM = 2600
#: a marker's blob radius at 2.6 m in the simulator: the disc (fx 12.5 mm / z = 1.75 px) plus the
#: partly covered and halo pixels above the threshold (the development cohort's median r_eq 2.2 px)
R_BLOB = 2.2


def _mask(centres: list[tuple[float, float]], r: float, shape: tuple[int, int] = (60, 60)) -> np.ndarray:
    img = np.zeros(shape, np.uint8)
    vv, uu = np.mgrid[:shape[0], :shape[1]]
    for cu, cv in centres:
        img[np.hypot(uu - cu, vv - cv) <= r] = 1
    return img


def _frame(centres: list[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    """IR (1, 60, 60) with saturated marker discs, depth 0 on them and a wall at 2.6 m behind."""
    m = _mask(centres, R_BLOB).astype(bool)
    ir = np.where(m, 65535, 1500).astype(np.uint16)[None]
    depth = np.where(m, 0, DEPTH_MM).astype(np.uint16)[None]
    return ir, depth


def _found(centres: list[tuple[float, float]], **cfg) -> np.ndarray:
    """Detections (N, 2) px of the frame of ``centres`` (no walkway ROI)."""
    ir, depth = _frame(centres)
    blobs, _ = detect_chunk(ir, depth, KernelCluster.Config(**cfg), K, None, (0, 0, 60, 60))
    return np.array([b[:2] for b in blobs[0]]).reshape(-1, 2)


def _matched(found: np.ndarray, truth: list[tuple[float, float]], tol: float = 1.0) -> int:
    """Truth centres with a detection within ``tol`` px."""
    if len(found) == 0:
        return 0
    return int(sum(np.hypot(*(found - np.asarray(t)).T).min() < tol for t in truth))


def test_split_kmeans_centres() -> None:
    two = [(20.0, 20.0), (22.6, 21.0)]  # 2.8 px apart: heavily overlapping discs
    cen, cnt = split_kmeans(_mask(two, R_BLOB), 2)
    assert _matched(cen, two, 0.6) == 2 and cnt.sum() == _mask(two, R_BLOB).sum()
    three = [(20.0, 20.0), (23.0, 20.5), (21.0, 23.2)]
    cen, _ = split_kmeans(_mask(three, R_BLOB), 3)
    assert _matched(cen, three, 0.8) == 3
    assert split_kmeans(_mask([(5.0, 5.0)], 0.6), 3) is None  # too few pixels for three markers


@pytest.mark.parametrize("dist", [2.0, 2.3, 2.6])
def test_two_merged_markers_give_two_candidates(dist: float) -> None:
    truth = [(25.0, 30.0), (25.0 + dist, 30.6)]
    # one contour, too round for the moment split (version 1.3): one candidate between the two
    assert split_touching(_mask(truth, R_BLOB), 1.7) is None
    old = _found(truth, split_area_ratio=0.0)
    assert len(old) == 1 and _matched(old, truth) < 2
    got = _found(truth)
    assert len(got) == 2 and _matched(got, truth) == 2


def test_three_merged_markers_give_three_candidates() -> None:
    truth = [(25.0, 30.0), (28.2, 30.5), (26.0, 33.3)]  # ankle, heel and the other foot's toe
    got = _found(truth)
    assert len(got) == 3 and _matched(got, truth) == 3
    two = _found(truth, split_area_ratio3=0.0)  # at most two: the three are not all found
    assert len(two) == 2 and _matched(two, truth) < 3


@pytest.mark.parametrize("centre", [(25.0, 30.0), (25.4, 30.7)])
def test_single_marker_is_not_split(centre: tuple[float, float]) -> None:
    got = _found([centre])
    assert len(got) == 1 and _matched(got, [centre], 0.3) == 1
    # two markers apart: two blobs, each one candidate
    apart = [centre, (centre[0] + 8.0, centre[1])]
    got = _found(apart)
    assert len(got) == 2 and _matched(got, apart, 0.3) == 2


def test_area_ratio_config_is_checked() -> None:
    with pytest.raises(ValidationError, match="split_area_ratio"):
        KernelCluster.Config(split_area_ratio=0.9)
    with pytest.raises(ValidationError, match="split_area_ratio3"):
        KernelCluster.Config(split_area_ratio=1.6, split_area_ratio3=1.5)
    KernelCluster.Config(split_area_ratio=0.0, split_area_ratio3=1.5)  # split off: ratio3 unused
    assert KernelCluster.version == "1.5"


def test_wand_marker_against_the_background_is_not_split() -> None:
    """A thigh-wand marker 2.75 m away seen against a wall 3.7 m behind it (the render of a walk with
    Codamotion gait wands), its thigh at 2.9 m 10 px to the side: at the wall's depth the blob is too
    large for one marker (radius ratio ~1.5) and was split into two halves 0.9 radii apart (version
    1.4); at the limb's depth it is one marker."""
    centre = (30.0, 30.0)
    m = _mask([centre], R_BLOB).astype(bool)
    ir = np.where(m, 65535, 1500).astype(np.uint16)[None]
    depth = np.full((60, 60), 3700, np.uint16)
    depth[:, 40:] = 2900  # the thigh the wand is fixed to, 10 px to the side
    depth[m] = 0
    depth = depth[None]
    cfg = KernelCluster.Config()
    one, _ = detect_chunk(ir, depth, cfg, K, None, (0, 0, 60, 60))
    two, _ = detect_chunk(ir, depth, cfg.model_copy(update={"split_float_gap_mm": 0.0}), K, None, (0, 0, 60, 60))
    assert len(one[0]) == 1 and np.hypot(one[0][0][0] - centre[0], one[0][0][1] - centre[1]) < 0.3
    assert len(two[0]) == 2  # version 1.4
    # a blob that is two merged markers is still split against the background
    pair = [(25.0, 30.0), (27.3, 30.6)]
    mp = _mask(pair, R_BLOB).astype(bool)
    ir2 = np.where(mp, 65535, 1500).astype(np.uint16)[None]
    depth2 = np.full((60, 60), 2600, np.uint16)
    depth2[mp] = 0
    got, _ = detect_chunk(ir2, depth2[None], cfg, K, None, (0, 0, 60, 60))
    assert _matched(np.array([b[:2] for b in got[0]]), pair) == 2


@pytest.fixture(scope="module")
def walk(simulated_walk) -> dict:
    return simulated_walk(pattern="healthy", seed=3, n_strides=2, camera={"distance_m": 2.6})


def test_marker_passing_a_static_reflector_is_kept(walk) -> None:
    """A reflector drawn on the wall behind the walk, hidden by the leg when the knee marker passes
    2.5 px from it: the knee is detected there, the reflector in none of the other frames."""
    j = 3  # a knee marker
    px, vis, blobs = walk["px"], walk["vis"], np.asarray(walk["blobs"].centroid_px, np.float64)
    d0 = np.linalg.norm(blobs - px[:, j:j + 1], axis=-1)
    ok = vis[:, j] & (np.nan_to_num(d0, nan=9.0).min(axis=1) < 0.5)
    t0 = int(np.flatnonzero(ok)[ok.sum() // 2])
    p = px[t0, j] + (2.5, 0.0)
    lo, hi = max(t0 - 16, 0), t0 + 16
    ir = np.array(walk["frames"].ir[lo:hi])
    depth = np.array(walk["frames"].depth[lo:hi])
    wall = int(np.percentile(depth[:, int(p[1]) - 3:int(p[1]) + 4, int(p[0]) - 3:int(p[0]) + 4], 90))
    vv, uu = np.mgrid[:ir.shape[1], :ir.shape[2]]
    rho = np.hypot(uu - p[0], vv - p[1])
    shown = []
    for t in range(hi - lo):
        win = depth[t][rho <= 4]
        near_marker = np.nan_to_num(np.linalg.norm(px[lo + t] - p, axis=1), nan=99.0).min() < 6
        if np.median(win[win > 0]) > wall - 100 and not near_marker:  # the wall shows: the reflector too
            ir[t][rho <= 1.2] = 65535
            depth[t][rho <= 2.2] = 0
            shown.append(t)
    assert 0 < len(shown) < hi - lo and (t0 - lo) not in shown
    scene = walk["scene"].model_copy(update={"params": {**walk["scene"].params,
                                                        "static_reflectors_px": [[float(p[0]), float(p[1]), 1.2]]}})
    frames = Frames(ir=ir, depth=depth, timestamp_us=np.asarray(walk["frames"].timestamp_us[lo:hi]))
    ctx = StageContext(trial=walk["ctx"].trial, node="t", frames=range(hi - lo))

    def near(cfg: dict, t: int, q: np.ndarray, tol: float) -> bool:
        cen = np.asarray(KernelCluster(cfg).run(ctx, frames=frames, scene=scene)["blobs"].centroid_px[t], np.float64)
        return bool((np.nan_to_num(np.linalg.norm(cen - q, axis=1), nan=99.0) < tol).any())

    assert near({}, t0 - lo, px[t0, j], 1.0)
    assert not near({"reflector_depth_margin_mm": 0.0}, t0 - lo, px[t0, j], 1.0)  # version 1.3: lost
    for t in shown:
        assert not near({}, t, p, 1.5)
