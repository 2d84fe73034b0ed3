"""Marker detectors: the method's kernel-cluster (Eq. 1-3, adaptive T) and the two baselines."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.clean.walkway_roi import WalkwayRoi
from kinegait.stages.common.blobs import fit_depth, grow, surface_depth_many
from kinegait.stages.common.synthetic_markers import WalkerSpec, synth_trial
from kinegait.stages.detect.fixed_threshold import FixedThreshold
from kinegait.stages.detect.kernel_cluster import (
    KernelCluster,
    adaptive_threshold,
    circle_offsets,
    circle_significant_values,
    eq1_centroid,
    kernel_cluster_merge,
)
from kinegait.stages.detect.simple_blob import SimpleBlob

from kinegait.artifacts import Frames
from kinegait.stage import StageContext
from kinegait.testing import StageContractTests
from kinegait.trial import TrialInfo


def test_circle_offsets_are_rings() -> None:
    rings = circle_offsets(4)
    assert len(rings) == 4
    for n, off in enumerate(rings, start=1):
        assert np.all(np.rint(np.hypot(off[:, 0], off[:, 1])) == n)
    assert len(rings[0]) == 8  # the 8-neighbourhood (diagonals round to 1)


def test_adaptive_threshold_weights_by_edge_area() -> None:
    # seed 1: bright for 2 circles then background; seed 2: 3 circles; seed 3: no edge
    kappa = np.array([[60000, 60000, 500, 400, 400], [60000, 60000, 60000, 300, 300],
                      [1000, 900, 800, 700, 600]], float)
    t, kappa_m, a_m = adaptive_threshold(kappa)
    assert a_m.tolist() == [3.0, 6.0, 0.0]  # sum of R_j up to i_m
    assert kappa_m[0] == pytest.approx(kappa[0].mean())
    assert t == pytest.approx((kappa[0].mean() * 3 + kappa[1].mean() * 6) / 9)
    t_in, km_in, _ = adaptive_threshold(kappa, kappa_mean="inner")
    assert km_in[0] == pytest.approx(60000) and t_in == pytest.approx(60000)
    assert np.isnan(adaptive_threshold(kappa[2:])[0])


def test_circle_significant_values_on_a_disc() -> None:
    ir = np.full((40, 40), 300, np.uint16)
    vv, uu = np.mgrid[0:40, 0:40]
    ir[np.hypot(vv - 20, uu - 20) <= 2.6] = 65535
    ir[5, 5] = 65535  # an outlier elsewhere does not matter
    k = circle_significant_values(ir, np.array([[20, 20]]), 5)
    assert k[0, 0] == 65535 and k[0, 1] == 65535 and k[0, 3] == 300


def _contour(points) -> np.ndarray:
    return np.asarray(points, np.int32).reshape(-1, 1, 2)


def test_eq1_rules() -> None:
    depth = np.full((30, 30), 2000, np.uint16)
    # > 5 points: ellipse centre
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    ring = np.column_stack([15 + 4 * np.cos(ang), 12 + 4 * np.sin(ang)]).round()
    u, v = eq1_centroid(_contour(ring), depth)
    assert u == pytest.approx(15, abs=0.2) and v == pytest.approx(12, abs=0.2)
    # 4 points: min-area rectangle centre
    assert eq1_centroid(_contour([[10, 10], [12, 10], [12, 12], [10, 12]]), depth) == pytest.approx((11, 11))
    # 2 points: mean, only when FitDepth(grow 3) = 1
    assert eq1_centroid(_contour([[10, 10], [11, 10]]), depth) == pytest.approx((10.5, 10))
    no_depth = np.zeros_like(depth)
    assert eq1_centroid(_contour([[10, 10], [11, 10]]), no_depth) is None
    # 1 point: accepted only when FitDepth(grow 2) = 0 (paper), or = 1 with the alternative reading
    assert eq1_centroid(_contour([[10, 10]]), no_depth) == (10.0, 10.0)
    assert eq1_centroid(_contour([[10, 10]]), depth) is None
    assert eq1_centroid(_contour([[10, 10]]), depth, single_point_fitdepth=1) == (10.0, 10.0)


def test_grow_fitdepth_surface_depth() -> None:
    depth = np.zeros((20, 20), np.uint16)
    depth[0:3, 0:3] = 2500
    assert grow((5, 5, 6, 6), 3, depth.shape) == (2, 2, 9, 9)
    assert grow((1, 1, 2, 2), 3, depth.shape) == (0, 0, 5, 5)
    assert fit_depth(depth, (2, 2, 9, 9)) == 1 and fit_depth(depth, (3, 3, 9, 9)) == 0
    depth[0:3, 0:3] = 4600  # beyond the reliable range (500, 4500]
    assert fit_depth(depth, (0, 0, 9, 9)) == 0
    depth[10:15, 10:15] = 3000
    depth[12, 12] = 0
    z = surface_depth_many(depth, np.array([[12.0, 12.0], [5.0, 15.0]]), 2)
    assert z[0] == 3000 and np.isnan(z[1])


def test_kernel_cluster_merge() -> None:
    uv = np.array([[10.0, 10.0], [11.0, 10.0], [30.0, 30.0]])
    m_uv, m_a, m_p = kernel_cluster_merge(uv, np.array([1.0, 3.0, 5.0]), 2.5, np.array([4, 6, 8]))
    assert len(m_uv) == 2
    assert np.allclose(m_uv[0], [10.75, 10.0]) and m_a.tolist() == [4.0, 5.0] and m_p.tolist() == [10, 8]


@pytest.fixture(scope="module")
def walk():
    tr = synth_trial(WalkerSpec(n_frames=24, seed=4, distance_m=2.6))
    frames = Frames(ir=tr.ir, depth=tr.depth, timestamp_us=tr.timestamp_us)
    ctx = StageContext(trial=TrialInfo(trial_id="w"), frames=range(24))
    scene = WalkwayRoi().run(ctx, frames=frames)["scene"]
    return tr, frames, ctx, scene


def _match(blobs, truth):
    cen = blobs.centroid_px
    d = np.linalg.norm(cen[:, None, :, :] - truth["marker_px"][:, :, None, :], axis=-1)
    return np.nanmin(np.where(np.isnan(d), np.inf, d), axis=2)


@pytest.mark.parametrize("cls", [KernelCluster, FixedThreshold, SimpleBlob])
def test_detectors_find_visible_markers_and_reject_clutter(walk, cls) -> None:
    tr, frames, ctx, scene = walk
    blobs = cls().run(ctx, frames=frames, scene=scene)["blobs"]
    assert blobs.centroid_px.shape[0] == 24
    dmin = _match(blobs, tr.truth)
    vis = tr.truth["visibility"] == 0
    assert (dmin[vis] < 2).mean() > 0.97
    assert np.median(dmin[vis & (dmin < 2)]) < 0.4
    # the distractor next to the camera (Z < 0.5 m) and the hot pixels never survive
    near = tr.truth["distractor_px"][2]
    found = blobs.centroid_px[~np.isnan(blobs.centroid_px[..., 0])]
    assert not (np.linalg.norm(found - near, axis=1) < 5).any()
    n_found = (~np.isnan(blobs.centroid_px[..., 0])).sum()
    assert n_found <= vis.sum() + 24 * 2  # few extras (partly occluded wall reflectors at the silhouette)


def test_kernel_cluster_without_scene_keeps_wall_reflectors(walk) -> None:
    _tr, frames, ctx, scene = walk
    with_roi = KernelCluster().run(ctx, frames=frames, scene=scene)["blobs"]
    without = KernelCluster().run(ctx, frames=frames)["blobs"]
    n_with = (~np.isnan(with_roi.centroid_px[..., 0])).sum()
    n_without = (~np.isnan(without.centroid_px[..., 0])).sum()
    assert n_without > n_with + 24  # the wall reflectors are kept without the ROI
    assert np.all((with_roi.threshold > 5000) & (with_roi.threshold < 65535))


def test_intensity_refinement_is_more_precise(walk) -> None:
    tr, frames, ctx, scene = walk
    vis = tr.truth["visibility"] == 0
    plain = _match(KernelCluster().run(ctx, frames=frames, scene=scene)["blobs"], tr.truth)
    fine = _match(KernelCluster({"centroid_refine": "intensity"}).run(ctx, frames=frames, scene=scene)["blobs"],
                  tr.truth)
    assert np.median(fine[vis & (fine < 2)]) < np.median(plain[vis & (plain < 2)])


class TestKernelClusterContract(StageContractTests):
    stage_class = KernelCluster


class TestFixedThresholdContract(StageContractTests):
    stage_class = FixedThreshold


class TestSimpleBlobContract(StageContractTests):
    stage_class = SimpleBlob
