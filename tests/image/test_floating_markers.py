"""Floating markers (kernel-cluster 1.1 step 4b, subject-model 1.1 step 2b) and the feet / upper split.

A marker on a thigh wand sees only the background around it in the depth image; its limb is a
few pixels away. Version 1.0 of both stages rejected it (surface outside the walkway ROI).
"""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.clean.walkway_roi import WalkwayRoi
from kinegait.stages.common.subject_estimate import estimate_model
from kinegait.stages.common.synthetic_markers import MARKER_LABELS, WalkerSpec, synth_trial
from kinegait.stages.detect.kernel_cluster import KernelCluster
from kinegait.stages.identify.subject_model import LABELS, SubjectModel

from kinegait.artifacts import Frames
from kinegait.stage import StageContext
from kinegait.trial import TrialInfo

N = 30
WAND_FRAMES = range(8, 20)
BACKGROUND_MM = 4400  # behind the walkway ROI
PAINT_HALF_PX = 8  # background square around the marker: larger than the 1.0 depth windows


def _painted_wand(half_px: int) -> tuple:
    """A synthetic walk (seed 4) with background depth in a square of half size ``half_px`` around its
    R_FEM marker in WAND_FRAMES where it is visible: (trial, painted depth, marker column, frames)."""
    tr = synth_trial(WalkerSpec(n_frames=N, seed=4, distance_m=2.6))
    depth = tr.depth.copy()
    j = MARKER_LABELS.index("R_FEM")
    painted = []
    for t in WAND_FRAMES:
        if tr.truth["visibility"][t, j] != 0:
            continue
        u, v = np.rint(tr.truth["marker_px"][t, j]).astype(int)
        win = depth[t, v - half_px:v + half_px + 1, u - half_px:u + half_px + 1]
        win[win > 0] = BACKGROUND_MM  # the marker's own pixels stay zero
        painted.append(t)
    assert len(painted) >= 8
    return tr, depth, j, np.array(painted)


@pytest.fixture(scope="module")
def wand():
    """A synthetic walk whose R_FEM marker has background depth all around it in WAND_FRAMES."""
    tr, depth, j, painted = _painted_wand(PAINT_HALF_PX)
    frames = Frames(ir=tr.ir, depth=depth, timestamp_us=tr.timestamp_us)
    ctx = StageContext(trial=TrialInfo(trial_id="wand"), frames=range(N))
    scene = WalkwayRoi().run(ctx, frames=Frames(ir=tr.ir, depth=tr.depth, timestamp_us=tr.timestamp_us))["scene"]
    return tr, frames, ctx, scene, np.array(painted), j


def _hits(centroids: np.ndarray, truth_px: np.ndarray) -> np.ndarray:
    """Per frame: is some centroid (T, B, 2) within 2 px of the truth pixel (T, 2)?"""
    d = np.linalg.norm(centroids - truth_px[:, None, :], axis=-1)
    return (np.nan_to_num(d, nan=np.inf) < 2).any(axis=1)


def test_detector_keeps_wand_markers(wand) -> None:
    tr, frames, ctx, scene, painted, j = wand
    old = KernelCluster({"float_window_px": 0}).run(ctx, frames=frames, scene=scene)["blobs"]
    new = KernelCluster().run(ctx, frames=frames, scene=scene)["blobs"]
    truth = tr.truth["marker_px"][:, j]
    assert _hits(old.centroid_px, truth)[painted].mean() < 0.3  # version 1.0: rejected
    assert _hits(new.centroid_px, truth)[painted].mean() > 0.9
    # no extra candidates elsewhere (the wall reflectors stay rejected)
    n_old, n_new = (np.isfinite(b.centroid_px[..., 0]).sum() for b in (old, new))
    assert n_new - n_old <= len(painted) + 2


def test_identify_labels_wand_markers_at_the_limb_depth(wand) -> None:
    tr, frames, ctx, scene, painted, j = wand
    blobs = KernelCluster().run(ctx, frames=frames, scene=scene)["blobs"]
    col = LABELS.index("R_FEM")
    truth = tr.truth["marker_px"][:, j]
    old = SubjectModel({"float_window_px": 0}).run(ctx, frames=frames, blobs=blobs, scene=scene)["markers"]
    new = SubjectModel().run(ctx, frames=frames, blobs=blobs, scene=scene)["markers"]
    err_old = np.linalg.norm(old.centroid_px[painted, col] - truth[painted], axis=-1)
    err_new = np.linalg.norm(new.centroid_px[painted, col] - truth[painted], axis=-1)
    assert (np.nan_to_num(err_old, nan=np.inf) < 2).mean() < 0.3  # version 1.0: dropped
    assert (np.nan_to_num(err_new, nan=np.inf) < 2).mean() > 0.8
    # the position comes from the thigh's surface, not from the background
    z = new.position_m[painted, col, 2]
    z_true = tr.truth["marker_position_m"][painted, j, 2]
    ok = np.isfinite(z)
    assert ok.sum() >= 6 and np.median(np.abs(z[ok] - z_true[ok])) < 0.1


def test_foot_split_admits_a_lifted_swing_heel() -> None:
    """A swing heel at 0.22 m with the knee at 0.38 m: version 1.0 (half way) calls it upper body."""
    rng = np.random.default_rng(0)
    t_n = 40
    # right side: knee, ankle, heel, toe (forward, w, h); the heel lifts in the last frame
    base = np.array([[0.0, -0.1, 0.38], [0.0, -0.1, 0.04], [-0.05, -0.1, 0.03], [0.1, -0.1, 0.03]])
    fc = np.repeat(base[None], t_n, axis=0) + rng.normal(0, 0.002, (t_n, 4, 3))
    fc[-1, 2, 2] = 0.22
    ok = np.ones((t_n, 4), bool)
    right = ok.copy()
    old = estimate_model(fc, ok, right, foot_knee_frac=0.5)
    new = estimate_model(fc, ok, right)
    assert old["foot_max_m"] < 0.22 < new["foot_max_m"] < 0.38


def test_near_rule_falls_back_to_a_thin_nearest_surface() -> None:
    """subject-model 1.1 step 2c: a knee whose own surface is only a thin strip of a window otherwise
    0.3 m farther (too little weight for a cluster) takes the nearest surface."""
    tr = synth_trial(WalkerSpec(n_frames=N, seed=4, distance_m=2.6))
    depth = tr.depth.copy()
    j = MARKER_LABELS.index("R_KNE")
    painted = []
    for t in WAND_FRAMES:
        if tr.truth["visibility"][t, j] != 0:
            continue
        u, v = np.rint(tr.truth["marker_px"][t, j]).astype(int)
        sl = (t, slice(v - PAINT_HALF_PX, v + PAINT_HALF_PX + 1), slice(u - PAINT_HALF_PX, u + PAINT_HALF_PX + 1))
        rows = np.arange(v - PAINT_HALF_PX, v + PAINT_HALF_PX + 1)[:, None]
        far = (rows < v + 5) & (depth[sl] > 0)  # the rows from v + 5 on (inside the window) keep the knee
        depth[sl] = np.where(far, depth[sl] + 300, depth[sl])
        painted.append(t)
    painted = np.array(painted)
    frames = Frames(ir=tr.ir, depth=depth, timestamp_us=tr.timestamp_us)
    ctx = StageContext(trial=TrialInfo(trial_id="thin"), frames=range(N))
    scene = WalkwayRoi().run(ctx, frames=Frames(ir=tr.ir, depth=tr.depth, timestamp_us=tr.timestamp_us))["scene"]
    blobs = KernelCluster().run(ctx, frames=frames, scene=scene)["blobs"]
    col = LABELS.index("R_KNE")
    z_true = tr.truth["marker_position_m"][painted, j, 2]

    def depth_err(cfg: dict) -> np.ndarray:
        m = SubjectModel(cfg).run(ctx, frames=frames, blobs=blobs, scene=scene)["markers"]
        ok = np.linalg.norm(m.centroid_px[painted, col] - tr.truth["marker_px"][painted, j], axis=-1) < 2
        return np.where(ok, np.abs(m.position_m[painted, col, 2] - z_true), np.inf)

    old, new = depth_err({"near_fallback_mm": 0.0}), depth_err({})
    assert (old > 0.15).mean() > 0.5  # version 1.0: the farther surface (or not labelled)
    assert (new < 0.05).mean() > 0.7


FAR_PAINT_HALF_PX = 15  # larger than step 2b's first widened window (half size <= 14 px for these radii)


def test_identify_retries_a_wider_window_for_a_marker_far_off_its_limb() -> None:
    """subject-model 1.21 (step 2b, ``float_retry_px``): a wand marker with background all around it
    beyond the first widened window is dropped by version 1.20 and kept, at its limb's depth, by a
    window ``float_retry_px`` wider again (candidates from the unpainted frames: the test is of the
    identify stage's depth, not of the detector)."""
    tr, depth, j, painted = _painted_wand(FAR_PAINT_HALF_PX)
    clean = Frames(ir=tr.ir, depth=tr.depth, timestamp_us=tr.timestamp_us)
    frames = Frames(ir=tr.ir, depth=depth, timestamp_us=tr.timestamp_us)
    ctx = StageContext(trial=TrialInfo(trial_id="far-wand"), frames=range(N))
    scene = WalkwayRoi().run(ctx, frames=clean)["scene"]
    blobs = KernelCluster().run(ctx, frames=clean, scene=scene)["blobs"]
    col = LABELS.index("R_FEM")
    truth = tr.truth["marker_px"][painted, j]
    old = SubjectModel({"float_retry_px": 0}).run(ctx, frames=frames, blobs=blobs, scene=scene)["markers"]
    new = SubjectModel().run(ctx, frames=frames, blobs=blobs, scene=scene)["markers"]

    def labelled(m) -> np.ndarray:
        return np.nan_to_num(np.linalg.norm(m.centroid_px[painted, col] - truth, axis=-1), nan=np.inf) < 2

    assert labelled(old).mean() < 0.3  # version 1.20: the first widened window saw only background
    assert labelled(new).mean() > 0.8
    z = new.position_m[painted, col, 2]
    z_true = tr.truth["marker_position_m"][painted, j, 2]
    ok = np.isfinite(z)
    assert ok.sum() >= 6 and np.median(np.abs(z[ok] - z_true[ok])) < 0.1
