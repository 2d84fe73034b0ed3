"""Renderer and sensor model: geometry, occlusion, noise statistics against the cited figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from kinegait.stages.common.mocap_io import MODEL_MARKERS
from kinegait.stages.source.simulator.engine import VIS_OCCLUDED, VIS_VISIBLE, SimParams, prepare, render_frames
from kinegait.stages.source.simulator.gaitgen import GaitParams, generate_gait
from kinegait.stages.source.simulator.render import RayGrid
from kinegait.stages.source.simulator.sensor import (
    NoiseBank,
    Sensor,
    SensorParams,
    fankhauser_sigma_mm,
    frame_times,
)
from scipy import ndimage

from kinegait.trial import KINECT_V2_DEFAULT_INTRINSICS


@pytest.fixture(scope="module")
def rendered():
    g = generate_gait(GaitParams(pattern="healthy", n_strides=2), seed=11)
    params = SimParams(drop_prob=0.0)
    prep = prepare(g, params, 11)
    blocks = list(render_frames(prep, params, 11))
    ir = np.concatenate([b[0] for b in blocks])
    depth = np.concatenate([b[1] for b in blocks])
    return prep, ir, depth


def test_frames_and_depth_range(rendered) -> None:
    prep, ir, depth = rendered
    assert ir.shape == depth.shape == (len(prep.timestamps_us), 424, 512)
    assert ir.dtype == depth.dtype == np.uint16
    valid = depth[depth > 0]
    assert valid.min() > 500 and valid.max() <= 4500
    assert (depth == 0).mean() < 0.5


def test_saturated_blob_centroids_match_truth(rendered) -> None:
    prep, ir, depth = rendered
    px, vis = prep.truth.marker_px, prep.truth.visibility
    errs = []
    for f in range(0, ir.shape[0], 3):
        lab, n = ndimage.label(ir[f] == 65535)
        if n == 0:
            continue
        cents = ndimage.center_of_mass(np.ones_like(lab), lab, range(1, n + 1))
        owners: dict[int, list[int]] = {}
        for m in range(len(MODEL_MARKERS)):
            if vis[f, m] != VIS_VISIBLE or prep.truth.visible_fraction[f, m] < 0.98:
                continue
            u, v = np.rint(px[f, m]).astype(int)
            k = lab[v, u]
            if k:
                owners.setdefault(int(k), []).append(m)
        for k, ms in owners.items():
            # one marker per blob (no other marker, even a partly hidden one, inside it)
            others = [o for o in range(len(MODEL_MARKERS)) if o not in ms and np.isfinite(px[f, o, 0])
                      and lab[int(np.clip(np.rint(px[f, o, 1]), 0, 423)), int(np.clip(np.rint(px[f, o, 0]), 0, 511))] == k]
            if len(ms) != 1 or others:
                continue
            cy, cx = cents[k - 1]
            errs.append(np.hypot(cx - px[f, ms[0], 0], cy - px[f, ms[0], 1]))
            # the marker's own pixels have no depth (saturated ToF measurement)
            assert (depth[f][lab == k] == 0).all()
    errs = np.array(errs)
    assert len(errs) > 100
    assert np.median(errs) < 0.2 and np.percentile(errs, 90) < 0.5


def test_visibility_and_occlusion(rendered) -> None:
    prep, ir, _ = rendered
    vis = prep.truth.visibility
    inside = (vis == VIS_VISIBLE) | (vis == VIS_OCCLUDED)
    idx = {n: i for i, n in enumerate(MODEL_MARKERS)}
    frac_occ = {n: (vis[:, i] == VIS_OCCLUDED).sum() / max(inside[:, i].sum(), 1) for n, i in idx.items()}
    # far-side shoulder and hip hidden behind the trunk, near-side leg markers mostly visible
    assert frac_occ["L_SHO"] > 0.9 and frac_occ["L_HIP"] > 0.9
    for n in ("R_KNE", "R_ANK", "R_HEE", "R_TOE"):
        assert frac_occ[n] < 0.2, (n, frac_occ[n])
    # the far leg is occluded by the near leg at times, and visible at others
    assert 0.05 < frac_occ["L_KNE"] < 0.95
    # occluded markers leave no saturated blob at their truth position
    f, m = np.argwhere(vis == VIS_OCCLUDED)[0]
    u, v = np.rint(prep.truth.marker_px[f, m]).astype(int)
    assert ir[f, v, u] < 65535 or vis[f, m] != VIS_OCCLUDED
    # distractors: saturated wherever not hidden by the subject
    d = np.rint(prep.truth.distractor_px).astype(int)
    assert (ir[0, d[:, 1], d[:, 0]] == 65535).sum() >= 3


def _flat_wall(z_m: float, n_frames: int, p: SensorParams) -> np.ndarray:
    rays = RayGrid.create(KINECT_V2_DEFAULT_INTRINSICS)
    Z = np.full((424, 512), z_m)
    cos = 1.0 / rays.nrm.astype(np.float64)  # fronto-parallel wall: incidence = ray angle
    alb = np.full((424, 512), 0.6)
    s = Sensor(Z, cos, alb, p, NoiseBank(np.random.default_rng(3), 424 * 512), KINECT_V2_DEFAULT_INTRINSICS.fx)
    return np.stack([s.frame(Z, cos, alb, None, [])[0] for _ in range(n_frames)]), np.stack(
        [s.frame(Z, cos, alb, None, [])[1] for _ in range(8)])


@pytest.mark.parametrize("z_m", [2.0, 3.0])
def test_axial_noise_matches_fankhauser(z_m: float) -> None:
    depth, _ir = _flat_wall(z_m, 120, SensorParams())
    centre = depth[:, 192:232, 236:276].astype(np.float64)  # near the optical axis, theta < 4 deg
    sd = centre.std(axis=0, ddof=1).mean()
    expected = float(fankhauser_sigma_mm(z_m, 0.0))  # 1.70 mm at 2 m, 2.70 mm at 3 m
    # uint16 rounding adds 1/12 mm^2 of variance
    assert sd == pytest.approx(np.sqrt(expected ** 2 + 1 / 12), rel=0.06)
    assert abs(centre.mean() - z_m * 1000) < 0.3
    # incidence angle matters: the image corners (theta ~ 40 deg) are noisier than the centre
    corner = depth[:, :30, :30].astype(np.float64).std(axis=0, ddof=1).mean()
    assert corner > sd


def test_ir_falloff_and_range_gate() -> None:
    p = SensorParams(ir_noise=False, axial_noise=False)
    _, ir2 = _flat_wall(2.0, 1, p)
    _, ir3 = _flat_wall(3.0, 1, p)
    c2 = ir2[0, 200:224, 244:268].mean() - p.ir_ambient
    c3 = ir3[0, 200:224, 244:268].mean() - p.ir_ambient
    assert c2 / c3 == pytest.approx(9 / 4, rel=0.02)  # 1/z^2
    far, _ = _flat_wall(4.8, 1, SensorParams())
    assert (far == 0).all()  # beyond MaxDepth 4.5 m
    near, _ = _flat_wall(0.45, 1, SensorParams())
    assert (near == 0).all()  # inside MinDepth 0.5 m


def test_fankhauser_table_values() -> None:
    # the reference's evaluated table (kinect_v2.md 2.1)
    assert fankhauser_sigma_mm(1.0, 0.0) == pytest.approx(1.30, abs=0.01)
    assert fankhauser_sigma_mm(3.0, np.radians(60)) == pytest.approx(4.78, abs=0.02)
    assert fankhauser_sigma_mm(2.0, np.radians(70)) == pytest.approx(5.16, abs=0.02)


def test_timestamps_and_dropped_frames() -> None:
    ts, keep = frame_times(3000, 30.0, np.random.default_rng(0), jitter_us=500.0, drop_prob=0.02)
    assert (np.diff(ts) > 0).all()
    assert (ts % 125 == 0).mean() > 0.99  # 0.125 ms device ticks
    dt = np.diff(ts)
    assert np.median(dt) == pytest.approx(33333, abs=130)
    assert 0.01 < 1 - keep.mean() < 0.03 and keep[0]


def test_hollow_markers_have_dark_centres() -> None:
    g = generate_gait(GaitParams(pattern="healthy", n_strides=1), seed=2)
    params = SimParams(distance_m=1.2, height_m=0.9, marker_diameter_m=0.04, drop_prob=0.0,
                       sensor=SensorParams(hollow_markers=True, hollow_min_radius_px=3.0))
    prep = prepare(g, params, 2)
    ir, depth, _ = next(iter(render_frames(prep, params, 2)))
    f = ir.shape[0] // 2
    vis = prep.truth.visibility[f]
    dark = 0
    for m in np.flatnonzero(vis == VIS_VISIBLE):
        u, v = np.rint(prep.truth.marker_px[f, m]).astype(int)
        win = ir[f, v - 8:v + 9, u - 8:u + 9]
        if win.size and ir[f, v, u] < 20000 and (win == 65535).sum() > 10:
            dark += 1
            assert depth[f, v, u] == 0
    assert dark >= 3


@pytest.mark.shared
def test_real_motion_renders(realgait_dir: Path) -> None:
    from kinegait.stages.common.mocap_io import load_motion, map_to_model

    motion = map_to_model(load_motion(realgait_dir / "opensim" / "rajagopal_motion_capture_walk.npz"))
    params = SimParams(drop_prob=0.0)
    prep = prepare(motion, params, 0)
    assert len(prep.timestamps_us) == pytest.approx(motion.n_frames / motion.rate_hz * 30, abs=2)
    vis = prep.truth.visibility
    i = MODEL_MARKERS.index("R_KNE")
    assert (vis[:, i] == VIS_VISIBLE).mean() > 0.3
    assert prep.truth.attrs["events"] and prep.truth.attrs["strides"]
    ir, depth, _ = next(iter(render_frames(prep, params, 0)))
    assert (ir == 65535).any() and (depth > 0).mean() > 0.5
    # knee truth from markers agrees with the walking range
    assert 40 < np.nanmax(prep.truth.knee_angle_deg) < 90


@pytest.mark.shared
def test_treadmill_like_capture_becomes_overground(realgait_dir: Path) -> None:
    from kinegait.stages.common.mocap_io import load_motion, map_to_model

    motion = map_to_model(load_motion(realgait_dir / "opensim" / "gait2354_subject01_walk1.npz"))
    prep = prepare(motion, SimParams(drop_prob=0.0), 0)
    assert "treadmill" in prep.truth.attrs["motion_source"]
    strides = [s for s in prep.truth.attrs["strides"] if s["length_m"] is not None]
    assert strides and all(1.0 < s["length_m"] < 1.7 for s in strides)  # ~1.1 m/s x 1.24 s
    # the subject walks to the right in the image (camera +X)
    px = prep.truth.marker_px[:, MODEL_MARKERS.index("R_HEE"), 0]
    assert np.nanmean(np.diff(px)) > 0


def test_sphere_cut_by_the_border_is_seen_only_in_the_image() -> None:
    """simulator 7: ``seen_fraction`` is the share of a sphere's disc the camera sees (unoccluded and
    inside the image); ``visible_fraction`` also counts the unoccluded part beyond the border."""
    from kinegait.stages.source.simulator.render import render_spheres

    rays = RayGrid.create(KINECT_V2_DEFAULT_INTRINSICS)
    H, W = rays.shape
    z = 2.75
    centre_ray = rays.d[H // 2, W // 2]
    # a disc centred on the image's right border (u = W - 0.5): half of it beyond
    edge_ray = rays.d[H // 2, W - 1] + 0.5 * rays.du[H // 2, W - 1]
    centres = np.stack([centre_ray * z, edge_ray * z, edge_ray * z])
    radii = np.full(3, 0.0125)
    Z = np.full((H, W), 4.0)
    far = render_spheres(centres[:2], radii[:2], rays, Z)
    assert far[0] is not None and far[1] is not None
    assert far[0].visible_fraction == pytest.approx(1.0) and far[0].seen_fraction == pytest.approx(1.0)
    assert far[1].visible_fraction == pytest.approx(1.0)
    assert far[1].seen_fraction == pytest.approx(0.5, abs=0.08)
    # the in-image part hidden behind a nearer surface (the other leg): seen by nothing
    Z[:, W - 8:] = 2.0
    hidden = render_spheres(centres[2:], radii[2:], rays, Z)[0]
    assert hidden is not None and hidden.seen_fraction < 0.05 and hidden.visible_fraction > 0.4
