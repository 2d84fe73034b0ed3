"""Depth restoration, subject-model labelling and tracking (identify stages)."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.clean.walkway_roi import WalkwayRoi
from kinegait.stages.common.bezier_relabel import bezier_predict
from kinegait.stages.common.depth_restore import along_ray, gather_windows, histogram_depths, ring_median_depth
from kinegait.stages.common.foot_model import label_feet
from kinegait.stages.common.subject_estimate import fit_stature, height_modes_to_labels
from kinegait.stages.common.synthetic_markers import MARKER_LABELS, WalkerSpec, synth_trial
from kinegait.stages.common.upper_body_model import label_upper, label_upper_joint
from kinegait.stages.detect.kernel_cluster import KernelCluster
from kinegait.stages.identify.subject_model import LABELS, SubjectModel, find_gaps, static_candidates
from kinegait.stages.identify.tracking import Tracking, find_seed, track_labels

from kinegait.artifacts import Frames
from kinegait.stage import StageContext
from kinegait.testing import StageContractTests
from kinegait.trial import TrialInfo


def test_labels_are_the_agreed_order() -> None:
    assert LABELS == MARKER_LABELS
    assert LABELS[:7] == ["R_SHO", "R_HIP", "R_FEM", "R_KNE", "R_ANK", "R_HEE", "R_TOE"]


def test_histogram_rules_pick_near_and_far_surfaces() -> None:
    depth = np.full((1, 30, 30), 2500, np.uint16)  # the marker's own skin
    depth[0, :, :12] = 2400                        # an arm 10 cm in front, on the left of the window
    depth[0, 13:17, 13:17] = 0                     # the marker's depth hole
    depth[0, :, 26:] = 4000                        # background
    vals, rel, ok = gather_windows(depth, np.array([0]), np.array([[15.0, 15.0]]), np.array([6]))
    assert vals.shape == (1, 169) and ok.sum() == 169 - 16 - 0
    near, far, dom = histogram_depths(vals, rel, window_mm=80.0)
    assert near[0] == pytest.approx(2400)          # T0 = Min(D): the arm (knee/ankle rule)
    assert far[0] == pytest.approx(2500)           # T1 = Max(D1), T0 = T1 - W: the skin behind the arm
    assert dom[0] == pytest.approx(2500)           # the surface around the centroid
    assert ring_median_depth(vals)[0] == pytest.approx(2500)
    # the near rule with a quantile takes the near edge of a curved surface
    curved = depth.copy()
    curved[0, :, 12:26] = 2500 + 4 * np.abs(np.arange(12, 26) - 15)[None, :]
    v2, r2, _ = gather_windows(curved, np.array([0]), np.array([[15.0, 15.0]]), np.array([6]))
    assert histogram_depths(v2, r2)[2][0] > 2504 and histogram_depths(v2, r2, near_quantile=0.0)[0][0] == 2400
    empty = np.full((1, 5), np.nan)
    assert np.isnan(histogram_depths(empty, np.zeros((1, 5)))[0][0])
    assert np.isnan(ring_median_depth(empty)[0])


def test_along_ray() -> None:
    p = np.array([[0.0, 0.0, 2.0], [3.0, 0.0, 4.0]])
    q = along_ray(p, -0.0125)
    assert q[0] == pytest.approx([0, 0, 1.9875])
    assert np.linalg.norm(q[1]) == pytest.approx(5 - 0.0125)
    assert np.cross(p[1], q[1]) == pytest.approx(np.zeros(3))


def test_bezier_prediction_is_exact_for_cubics() -> None:
    t = np.arange(7.0)
    traj = np.stack([0.1 * t**3 - t, 2 * t**2, np.full(7, 3.0)], axis=-1)
    for n in (4, 6):
        pred = bezier_predict(traj[6 - n:6])
        assert pred == pytest.approx(traj[6], abs=1e-9)
    with pytest.raises(ValueError, match="at least 4"):
        bezier_predict(traj[:3])


def test_static_candidates() -> None:
    t_n = 50
    cen = np.full((t_n, 2, 2), np.nan)
    cen[:, 0] = [100.2, 50.1]                        # a reflector on the wall
    cen[:, 1] = np.column_stack([np.arange(t_n) * 3.0, np.full(t_n, 80.0)])  # a moving marker
    cen[20:30, 1] = [60.0, 80.0]                     # ... resting for 10 frames (stance)
    ok = np.isfinite(cen[..., 0])
    st = static_candidates(cen, ok, max_frames=30)
    assert st[:, 0].all() and not st[:, 1].any()


def test_label_upper_by_height_with_missing() -> None:
    heights = {0: 1.42, 1: 0.9, 2: 0.7, 3: 0.49, 4: 0.08, 5: 0.04, 6: 0.03}
    assert label_upper(np.array([0.69, 1.40, 0.50]), heights, 0.15) == [2, 0, 3]
    assert label_upper(np.array([1.1]), heights, 0.15) == [-1]


def test_label_upper_joint_uses_segment_lengths() -> None:
    model = {"heights_m": {0: 1.42, 1: 0.9, 2: 0.7, 3: 0.49, 4: 0.06, 5: 0.04, 6: 0.03}, "D0": 0.52, "D1": 0.2,
             "D2": 0.21}
    # (forward, w, h): right hip/femur/knee and the left femur seen through a gap (right thigh's depth)
    fc = np.array([[0.00, -0.16, 0.90],   # R_HIP
                   [0.04, -0.12, 0.70],   # R_FEM
                   [0.08, -0.12, 0.49],   # R_KNE
                   [-0.10, -0.12, 0.71],  # L_FEM, same depth as the right thigh
                   [-0.17, 0.01, 0.50]])  # L_KNE
    labels = label_upper_joint(fc, model, w_mid=-0.05, gate_m=0.15)
    assert labels.tolist() == [1, 2, 3, 6, 7]
    assert label_upper_joint(fc[:0], model, -0.05, 0.15).tolist() == []


def test_stature_and_height_modes_without_shoulder_markers() -> None:
    rng = np.random.default_rng(3)
    # a 1.60 m subject wearing hip, low thigh and knee markers only (no shoulder marker)
    h = np.concatenate([rng.normal(0.83, 0.01, 300), rng.normal(0.50, 0.01, 300), rng.normal(0.45, 0.008, 300)])
    stature = fit_stature(h)
    assert 1.5 < stature < 1.7
    template = [0.818 * stature, 0.52 * stature, 0.40 * stature, 0.285 * stature]
    modes = height_modes_to_labels(h, template)
    assert set(modes) == {1, 2, 3}  # HIP, FEM, KNE; no SHO
    assert modes[1] == pytest.approx(0.83, abs=0.01) and modes[2] == pytest.approx(0.50, abs=0.01)
    assert modes[3] == pytest.approx(0.45, abs=0.01)
    assert height_modes_to_labels(h[:5], template) == {}


def test_label_feet_groups_two_triangles() -> None:
    model = {"heights_m": {0: 1.4, 1: 0.9, 2: 0.7, 3: 0.5, 4: 0.08, 5: 0.04, 6: 0.03}, "AH": 0.067, "AT": 0.155,
             "HT": 0.22, "KA": 0.43}
    # right foot (w = -0.1) at s = 0; left foot (w = +0.1) at s = 0.5, in (forward, w, h)
    foot = np.array([[0.0, 0.0, 0.08], [-0.06, 0.0, 0.045], [0.15, 0.0, 0.035]])
    right = foot + np.array([0.0, -0.1, 0.0])
    left = foot + np.array([0.5, 0.1, 0.0])
    fc = np.vstack([left[[2, 0]], right[[1, 2, 0]], left[[1]]])
    labels, _ = label_feet(fc, model, w_mid=0.0, far_lateral_cost=0.0)
    # R_ANK, R_HEE, R_TOE = 0, 1, 2; L_ANK, L_HEE, L_TOE = 3, 4, 5
    assert labels.tolist() == [5, 3, 1, 2, 0, 4]
    assert label_feet(fc, model, w_mid=0.0)[0].tolist() == [5, 3, 1, 2, 0, 4]  # the prior does not override
    labels, _ = label_feet(fc[2:5], model, w_mid=0.0)
    assert labels.tolist() == [1, 2, 0]
    # the far foot's ankle and heel stay together as a left-foot pair
    assert label_feet(fc[[1, 5]], model, w_mid=0.0)[0].tolist() == [3, 4]
    # the knee-ankle (shank) term picks the ankle under the right knee
    knee = right[0, [0, 2]] + np.array([0.0, 0.43])
    assert label_feet(fc[2:5], model, w_mid=0.0, knees=(knee, None))[0].tolist() == [1, 2, 0]


def test_find_gaps() -> None:
    found = np.ones((10, 14), bool)
    found[3:5, 2] = False
    found[:2, 4] = False  # before the first observation: not a gap
    gaps = find_gaps(found, np.arange(10) / 10)
    assert gaps == [{"marker": "R_FEM", "start_s": 0.3, "end_s": 0.4}]


def test_track_labels_follows_moving_points() -> None:
    t_n = 12
    pos = np.zeros((t_n, 14, 3))
    for j in range(14):
        pos[:, j] = np.column_stack([np.arange(t_n) * 0.03 + j * 0.2, np.full(t_n, j * 0.1), np.full(t_n, 2.5)])
    rng = np.random.default_rng(0)
    perm = np.array([rng.permutation(14) for _ in range(t_n)])  # candidates shuffled per frame
    pos_c = np.take_along_axis(pos, perm[..., None], axis=1)
    truth = np.argsort(perm, axis=1)  # blob index of each label
    lab = np.full((t_n, 14), -1)
    lab[:4] = truth[:4]
    lab[6] = truth[6][::-1]  # a bad model labelling later on must not matter
    conf = np.ones((t_n, 14))
    ok = np.ones((t_n, 14), bool)
    assert find_seed(lab, 3, 10) == 2
    info = track_labels(lab, conf, ok, pos_c, np.ones((t_n, 14)), seed_frames=3, seed_min_labels=10, gate_m=0.1,
                        max_coast_frames=3)
    assert info["seed_frame"] == 2
    assert (lab == truth).all()


@pytest.fixture(scope="module", params=[1, -1], ids=["+X", "-X"])
def pipeline(request):
    spec = WalkerSpec(n_frames=60, seed=5, distance_m=2.6, direction=request.param, start_x_m=-1.0)
    tr = synth_trial(spec)
    frames = Frames(ir=tr.ir, depth=tr.depth, timestamp_us=tr.timestamp_us)
    ctx = StageContext(trial=TrialInfo(trial_id="p"))
    scene = WalkwayRoi().run(ctx, frames=frames)["scene"]
    blobs = KernelCluster().run(StageContext(trial=ctx.trial, frames=range(60)), frames=frames, scene=scene)["blobs"]
    return tr, frames, ctx, scene, blobs, request.param


def _accuracy(markers, truth) -> float:
    vis = truth["visibility"] == 0
    err = np.linalg.norm(markers.centroid_px - truth["marker_px"], axis=-1)
    return float((vis & (err < 2)).sum() / vis.sum())


def test_subject_model_labels_and_positions(pipeline) -> None:
    tr, frames, ctx, scene, blobs, direction = pipeline
    m = SubjectModel().run(ctx, frames=frames, blobs=blobs, scene=scene)["markers"]
    assert m.labels == LABELS and m.position_m.shape == (60, 14, 3) and m.frame == "camera"
    assert m.progression_axis == ("+X" if direction > 0 else "-X") and m.vertical_axis == "-Y"
    assert _accuracy(m, tr.truth) > 0.97
    vis = tr.truth["visibility"] == 0
    err = np.linalg.norm(m.centroid_px - tr.truth["marker_px"], axis=-1)
    good = vis & (err < 2)
    e3 = np.linalg.norm(m.position_m - tr.truth["marker_position_m"], axis=-1)[good]
    assert np.median(e3) < 0.012  # the simulator benchmark measures the accuracy; this is a sanity bound
    # always hidden behind the trunk: (almost) never labelled
    assert np.isfinite(m.position_m[:, LABELS.index("L_SHO"), 0]).mean() < 0.1
    assert m.valid.mean() > 0.8 and (m.confidence[~np.isnan(m.position_m[..., 0])] > 0).all()
    assert m.time_s[0] == 0 and m.time_s[1] == pytest.approx(1 / 30, abs=1e-4)


def test_depth_methods_differ_as_expected(pipeline) -> None:
    tr, frames, ctx, scene, blobs, _ = pipeline
    vis = tr.truth["visibility"] == 0
    out = {}
    for method in ("histogram", "sphere-centre", "ring-median"):
        m = SubjectModel({"depth_method": method}).run(ctx, frames=frames, blobs=blobs, scene=scene)["markers"]
        err = np.linalg.norm(m.centroid_px - tr.truth["marker_px"], axis=-1)
        good = vis & (err < 2)
        out[method] = np.median((m.position_m - tr.truth["marker_position_m"])[..., 2][good])
    # the skin lies one marker radius behind the marker centre: the surface rules read deep by ~12 mm
    assert out["histogram"] == pytest.approx(0.0125, abs=0.004)
    assert out["ring-median"] == pytest.approx(0.0125, abs=0.004)
    assert abs(out["sphere-centre"]) < 0.004


def test_frontal_offsets_push_markers_along_the_ray(pipeline) -> None:
    _tr, frames, ctx, scene, blobs, _ = pipeline
    # step 2e off: its running median of w moves each point by the neighbours' rays' share of the offset
    base = SubjectModel({"frontal_offsets_m": {}, "lateral_median_s": 0}).run(ctx, frames=frames, blobs=blobs,
                                                                               scene=scene)["markers"]
    moved = SubjectModel({"frontal_offsets_m": {"KNE": 0.05}, "lateral_median_s": 0}).run(
        ctx, frames=frames, blobs=blobs, scene=scene)["markers"]
    j = LABELS.index("R_KNE")
    has = np.isfinite(base.position_m[:, j, 0])
    d = np.linalg.norm(moved.position_m[has, j], axis=1) - np.linalg.norm(base.position_m[has, j], axis=1)
    assert has.any() and np.allclose(d, 0.05)
    k = LABELS.index("R_HIP")
    assert np.array_equal(moved.position_m[:, k], base.position_m[:, k], equal_nan=True)
    # a per-trial fact (subject model) overrides the Config
    info = ctx.trial.model_copy(update={"subject_model": {"kne_offset_m": 0.0}})
    again = SubjectModel({"frontal_offsets_m": {"KNE": 0.05}, "lateral_median_s": 0}).run(
        StageContext(trial=info), frames=frames, blobs=blobs, scene=scene)["markers"]
    assert np.array_equal(again.position_m[:, j], base.position_m[:, j], equal_nan=True)


def test_tracking_labeller(pipeline) -> None:
    tr, frames, ctx, scene, blobs, _ = pipeline
    m = Tracking().run(ctx, frames=frames, blobs=blobs, scene=scene)["markers"]
    assert m.labels == LABELS
    # tracking 1.4 (seeded with subject-model 1.5's thigh depths): 90.2 / 97.7 % (+X / -X); 1.3 (subject-model
    # 1.4's floor mask): 88.3 / 95.9 %; 1.2: 90.2 / 91.7 %
    assert _accuracy(m, tr.truth) > 0.85


def test_frame_count_mismatch_is_an_error(pipeline) -> None:
    _tr, frames, ctx, scene, blobs, _ = pipeline
    short = Frames(ir=np.asarray(frames.ir)[:10], depth=np.asarray(frames.depth)[:10],
                   timestamp_us=frames.timestamp_us[:10])
    with pytest.raises(ValueError, match="blobs have 60 frames"):
        SubjectModel().run(ctx, frames=short, blobs=blobs, scene=scene)


class TestSubjectModelContract(StageContractTests):
    stage_class = SubjectModel


class TestTrackingContract(StageContractTests):
    stage_class = Tracking


def test_stature_fit_is_not_pulled_by_the_thigh_markers_height() -> None:
    """Version 1.7: a thigh marker may sit anywhere between knee and hip. The heights of a real
    Plug-in-Gait render (1.749 m subject: hip 0.926, thigh 0.571, knee 0.449 m) fitted the FEM
    template height to the thigh marker and the stature to ~1.46 m."""
    rng = np.random.default_rng(0)
    h = np.concatenate([0.926 + rng.normal(0, 0.01, 200), 0.571 + rng.normal(0, 0.01, 200),
                        0.449 + rng.normal(0, 0.01, 200)])
    assert fit_stature(h) == pytest.approx(1.749, abs=0.05)
    assert fit_stature(h, thigh_band_cost_m=None) < 1.5  # version 1.6


def test_stature_fit_needs_knee_markers_at_the_knee_level() -> None:
    """Version 1.7: without a shoulder marker, hip markers read as shoulders and thigh markers as
    hips fit a short stature (a 1.90 m Plug-in-Gait render: 1.30 m, 73 % labelled); the knee level
    must hold candidates (the method's marker set always has knee markers)."""
    rng = np.random.default_rng(1)
    h = np.concatenate([1.02 + rng.normal(0, 0.015, 100), 0.65 + rng.normal(0, 0.01, 70),
                        0.50 + rng.normal(0, 0.02, 110)])
    assert fit_stature(h, knee_support_frac=0.0) < 1.4  # the alias (version 1.6)
    assert 1.65 < fit_stature(h) < 2.0
