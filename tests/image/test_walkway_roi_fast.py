"""walkway-roi speed-ups keep the scene: sparse frame reads, grid-only median/projection, batched RANSAC.

The reference below is the stage as it was before the speed-ups (version 1.0 code, per-frame
zarr reads, full-image projections, one RANSAC hypothesis at a time), kept as a slow test
helper. The fast stage must give the same scene on simulated trials, with and without floor
calibration, read from a lazy trial store.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from kinegait.stages.clean.walkway_roi import (
    WalkwayRoi,
    _nanmedian_frames,
    estimate_floor_square,
    grid_projection,
    lane_width_from_motion,
    static_reflectors,
)
from kinegait.stages.common.camera import depth_to_points
from kinegait.stages.common.synthetic_markers import WalkerSpec, synth_trial
from kinegait.stages.common.walkway import fit_plane, ransac_plane, scene_params, to_floor_coords

from kinegait.artifacts import Frames
from kinegait.framereader import _read_frames_blosc, read_frames_at
from kinegait.stage import StageContext
from kinegait.store import TrialStore
from kinegait.trial import SceneCalibration, TrialInfo


# ------------------------------------------------------------------ slow reference (version 1.0)
def ref_ransac_plane(points, threshold_m=0.02, iterations=200, max_tilt_deg=35.0, seed=0):
    p = np.asarray(points, np.float64)
    p = p[np.isfinite(p).all(axis=1)]
    rng = np.random.default_rng(seed)
    up = np.array([0.0, -1.0, 0.0])
    cos_tilt = np.cos(np.radians(max_tilt_deg))
    best = np.zeros(len(p), bool)
    for _ in range(iterations):
        s = p[rng.choice(len(p), 3, replace=False)]
        n = np.cross(s[1] - s[0], s[2] - s[0])
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n /= norm
        if n @ up < 0:
            n = -n
        if n @ up < cos_tilt:
            continue
        inl = np.abs(p @ n - n @ s[0]) < threshold_m
        if inl.sum() > best.sum():
            best = inl
    if best.sum() < 0.1 * len(p):
        raise ValueError("no plane")
    n, d = fit_plane(p[best])
    return n, d, np.abs(p @ n + d) < threshold_m


def ref_estimate_floor_square(d, points_fn, *, ransac_threshold_m, motion_threshold_m, beta_deg, lane_margin_m,
                              stride_px=4, seed=0):
    dd = d.astype(np.float64)
    dd[dd == 0] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(dd, axis=0)
    pts = points_fn(np.nan_to_num(med, nan=0.0))
    lower = pts[pts.shape[0] // 2::stride_px, ::stride_px].reshape(-1, 3)
    n, off, _ = ref_ransac_plane(lower, threshold_m=ransac_threshold_m, seed=seed)
    allp = pts[::stride_px, ::stride_px].reshape(-1, 3)
    finite = np.isfinite(allp).all(axis=1)
    floor_pts = allp[finite & (np.abs(allp @ n + off) < ransac_threshold_m)]
    c0 = floor_pts.mean(axis=0)
    ex = np.array([1.0, 0.0, 0.0])
    a = ex - (ex @ n) * n
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    if b @ c0 < 0:
        b = -b
    moving = []
    for f in range(d.shape[0]):
        with np.errstate(invalid="ignore"):
            mv = np.abs(dd[f] - med) > motion_threshold_m * 1000.0
        mv = mv[::stride_px, ::stride_px]
        if mv.any():
            p = points_fn(np.where(mv, d[f, ::stride_px, ::stride_px], 0).astype(np.float64))
            p = p[np.isfinite(p).all(axis=-1)]
            moving.append(p[(p @ n + off) > 0.05])
    mov = np.concatenate(moving) if moving else np.zeros((0, 3))
    src = mov if len(mov) >= 30 else floor_pts
    w0, w1 = np.percentile((src - c0) @ b, [5, 95])
    w0, w1 = w0 - lane_margin_m, w1 + lane_margin_m
    cam_s, cam_w = float(a @ -c0), float(b @ -c0)
    half = (0.5 * (w0 + w1) - cam_w) * np.tan(np.radians(beta_deg) / 2)
    corners = np.array([c0 + si * a + wi * b for si, wi in
                        [(cam_s - half, w0), (cam_s + half, w0), (cam_s + half, w1), (cam_s - half, w1)]])
    corners -= np.outer(corners @ n + off, n)
    return corners, {"floor_inliers": len(floor_pts), "moving_points": len(mov),
                     "lane_from": "motion" if src is mov else "visible-floor"}


def ref_static_reflectors(ir_frames, threshold_counts, min_fraction=0.5, tol_px=1.5):
    import cv2

    k = ir_frames.shape[0]
    cents, radii, frame = [], [], []
    for f in range(k):
        mask = (np.asarray(ir_frames[f]) >= threshold_counts).astype(np.uint8)
        num, _lab, stats, cen = cv2.connectedComponentsWithStats(mask, connectivity=8)
        for c in range(1, num):
            cents.append(cen[c])
            radii.append(np.sqrt(stats[c, cv2.CC_STAT_AREA] / np.pi))
            frame.append(f)
    if not cents:
        return np.zeros((0, 3))
    cen_a, rad_a, fr_a = np.asarray(cents), np.asarray(radii), np.asarray(frame)
    close = np.linalg.norm(cen_a[:, None] - cen_a[None], axis=-1) <= tol_px
    counts = np.array([len(np.unique(fr_a[close[i]])) for i in range(len(cen_a))])
    static = counts >= max(2, int(np.ceil(min_fraction * k)))
    out, taken = [], np.zeros(len(cen_a), bool)
    for i in np.flatnonzero(static):
        if taken[i]:
            continue
        grp = close[i] & static
        taken |= grp
        out.append([*cen_a[grp].mean(axis=0).tolist(), float(rad_a[grp].max())])
    return np.asarray(out).reshape(-1, 3)


def ref_lane_width_from_motion(depth_frames, points_fn, params, motion_threshold_m, stride_px=4):
    d = np.asarray(depth_frames, np.float64)[:, ::stride_px, ::stride_px]
    d[d == 0] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(d, axis=0)
    ws = []
    for f in range(d.shape[0]):
        with np.errstate(invalid="ignore"):
            mv = np.abs(d[f] - med) > motion_threshold_m * 1000.0
        if not mv.any():
            continue
        full = np.zeros((depth_frames.shape[1], depth_frames.shape[2]))
        full[::stride_px, ::stride_px] = np.where(mv, d[f], 0.0)
        p = points_fn(full)[::stride_px, ::stride_px][mv]
        p = p[np.isfinite(p).all(axis=1)]
        fc = to_floor_coords(params, p)
        ws.append(fc[fc[:, 2] > 0.05, 1])
    w = np.concatenate(ws) if ws else np.zeros(0)
    if w.size < 30:
        return None
    lo, hi = np.percentile(w, [5, 95])
    return float(lo), float(hi)


def reference_scene(frames: Frames, info: TrialInfo, cfg: WalkwayRoi.Config = WalkwayRoi.Config()) -> dict:
    """Scene params of the version-1.0 stage (per-frame reads through zarr, full projections)."""
    k = info.intrinsics
    n = frames.depth.shape[0]
    idx = np.unique(np.linspace(0, n - 1, min(cfg.auto_frames, n)).round().astype(int))
    depth = np.stack([np.asarray(frames.depth[int(i)]) for i in idx]) * info.depth_unit_mm

    def points_fn(dmm):
        return depth_to_points(dmm, k, 1.0, cfg.pixel_offset_px)

    diag = {}
    if info.scene.floor_corners_camera_m is not None:
        corners, source = np.asarray(info.scene.floor_corners_camera_m, np.float64), "calibration"
    else:
        corners, diag = ref_estimate_floor_square(depth, points_fn, ransac_threshold_m=cfg.ransac_threshold_m,
                                                  motion_threshold_m=cfg.motion_threshold_m, beta_deg=cfg.beta_deg,
                                                  lane_margin_m=cfg.lane_margin_m)
        source = "ransac"
    params = scene_params(corners, beta_deg=cfg.beta_deg, lateral_margin_m=cfg.lateral_margin_m,
                          height_min_m=cfg.height_min_m, height_max_m=cfg.height_max_m, z_min_m=cfg.z_min_m,
                          z_max_m=cfg.z_max_m)
    params["corners_source"] = source
    if cfg.lane_from_motion and n >= 2:
        lane = ref_lane_width_from_motion(depth, points_fn, params, cfg.motion_threshold_m)
        if lane is not None:
            params["w_min_m"] = max(params["w_min_m"], lane[0] - cfg.lane_margin_m)
            params["w_max_m"] = min(params["w_max_m"], lane[1] + cfg.lane_margin_m)
            params["lane_from_motion_m"] = [lane[0], lane[1]]
    ir = np.stack([np.asarray(frames.ir[int(i)]) for i in idx])
    params["static_reflectors_px"] = ref_static_reflectors(ir, cfg.static_threshold_counts,
                                                           cfg.static_min_fraction).tolist()
    params["pixel_offset_px"] = cfg.pixel_offset_px
    params.update(diag)
    return params


def assert_same_scene(fast: dict, ref: dict, atol_m: float = 1e-6) -> None:
    """Every scene parameter equal within ``atol_m`` (floats; lists elementwise) or exactly (others)."""
    assert fast.keys() == ref.keys()
    for key, want in ref.items():
        got = fast[key]
        if isinstance(want, (str, bool)) or want is None:
            assert got == want, key
        else:
            np.testing.assert_allclose(np.asarray(got, float), np.asarray(want, float), atol=atol_m, rtol=0,
                                       err_msg=key)


# ------------------------------------------------------------------------------------- tests
@pytest.fixture(scope="module")
def stored_trials(tmp_path_factory):
    """Simulated walks written as lazy trial stores (blosc-compressed zarr frames, 32-frame chunks)."""
    out = []
    for seed, n, dist in ((1, 70, 2.5), (2, 45, 2.9), (5, 90, 2.2)):
        tr = synth_trial(WalkerSpec(n_frames=n, seed=seed, distance_m=dist))
        info = TrialInfo(trial_id=f"s{seed}")
        path = tmp_path_factory.mktemp("walk") / f"s{seed}.zarr"
        with TrialStore.create(path, info) as st:
            st.frames_writer().append(tr.ir, tr.depth, tr.timestamp_us)
        out.append((TrialStore.open(path), tr))
    return out


def test_read_frames_at_matches_plain_indexing(stored_trials) -> None:
    store, tr = stored_trials[2]
    frames = store.read_frames()  # lazy zarr arrays
    idx = [0, 1, 31, 32, 33, 63, 64, 89, 89, 45]  # chunk edges, the partial last chunk, a repeat
    for lazy, mem in ((frames.depth, tr.depth), (frames.ir, tr.ir)):
        got = read_frames_at(lazy, idx)
        assert got.dtype == mem.dtype and np.array_equal(got, mem[idx])
        assert np.array_equal(read_frames_at(np.asarray(mem), idx), mem[idx])
    with pytest.raises(IndexError, match=r"outside 0\.\.89"):
        read_frames_at(frames.depth, [90])


def test_blosc_block_reads_equal_zarr_decoding(stored_trials) -> None:
    """The store's frame arrays take the Blosc-block path (not the fallback), bit for bit zarr's frames."""
    for store, tr in stored_trials:
        frames = store.read_frames()
        n = tr.ir.shape[0]
        idx = np.unique(np.r_[0, 31, 32, n - 1, np.linspace(0, n - 1, 9).round().astype(int)])
        for lazy, mem in ((frames.depth, tr.depth), (frames.ir, tr.ir)):
            got = lazy.blocks_at(idx)
            assert lazy._zarr is None, "trial-store frames should be read block-wise, without zarr"
            assert got.dtype == mem.dtype and np.array_equal(got, mem[idx])
            assert np.array_equal(got, np.asarray(lazy.get_orthogonal_selection((idx,))))
    # arrays laid out otherwise (chunks split within a frame, other codecs) fall back to zarr
    import zarr

    # a store other than a local folder: zarr's byte-range reads
    mem = zarr.create_array(store={}, shape=frames.ir.shape, chunks=frames.ir.chunks, dtype=frames.ir.dtype,
                            compressors=frames.ir.compressors)
    mem[...] = tr.ir
    got = _read_frames_blosc(mem, idx)
    assert got is not None and np.array_equal(got, tr.ir[idx])

    other = zarr.create_array(store={}, shape=(40, 8, 8), chunks=(32, 4, 8), dtype="uint16")
    other[...] = np.arange(40 * 64, dtype=np.uint16).reshape(40, 8, 8)
    assert _read_frames_blosc(other, np.array([3, 35])) is None
    assert np.array_equal(read_frames_at(other, [35, 3]), other[...][[35, 3]])


@pytest.mark.parametrize("calibrated", [False, True])
def test_stage_scene_equals_reference(stored_trials, calibrated) -> None:
    for store, tr in stored_trials:
        info = store.info
        if calibrated:
            info = info.model_copy(update={"scene": SceneCalibration(floor_corners_camera_m=tr.floor_corners_m.tolist())})
        frames = store.read_frames()
        # the reference is version 1.0, whose wedge was beta / 2 (the sensor's: test_walkway_roi.py)
        fast = WalkwayRoi({"wedge": "beta"}).run(StageContext(trial=info), frames=frames)["scene"].params
        ref = reference_scene(frames, info)
        assert fast["corners_source"] == ("calibration" if calibrated else "ransac")
        assert len(ref["static_reflectors_px"]) > 0 and "lane_from_motion_m" in ref  # both paths exercised
        assert_same_scene(fast, ref)


def test_batched_ransac_equals_loop() -> None:
    rng = np.random.default_rng(4)
    for tilt in (0.0, 0.15, 0.3):
        floor = np.column_stack([rng.uniform(-2, 2, 3000), np.full(3000, 0.9), rng.uniform(1, 4, 3000)])
        floor[:, 1] += tilt * (floor[:, 2] - 2.5) + rng.normal(0, 0.004, 3000)
        clutter = rng.uniform([-2, -1, 1], [2, 0.8, 4], (2500, 3))
        pts = np.vstack([floor, clutter, np.full((10, 3), np.nan)])
        for seed in (0, 3):
            n, d, inl = ransac_plane(pts, threshold_m=0.025, seed=seed)
            n0, d0, inl0 = ref_ransac_plane(pts, threshold_m=0.025, seed=seed)
            np.testing.assert_allclose(n, n0, atol=1e-9)
            assert d == pytest.approx(d0, abs=1e-9) and np.array_equal(inl, inl0)
    with pytest.raises(ValueError, match="no near-horizontal plane"):
        ransac_plane(np.column_stack([np.full(500, 1.0), rng.uniform(-1, 1, 500), rng.uniform(1, 4, 500)]))


def test_functions_equal_reference_on_memory_frames() -> None:
    tr = synth_trial(WalkerSpec(n_frames=40, seed=7))
    k = TrialInfo(trial_id="x").intrinsics
    idx = np.linspace(0, 39, 9).round().astype(int)
    depth = tr.depth[idx].astype(np.float64)

    def points_fn(dmm):
        return depth_to_points(dmm, k, 1.0, 0.5)

    grid_fn = grid_projection(k, 512, 424, 0.5)
    kw = {"ransac_threshold_m": 0.025, "motion_threshold_m": 0.15, "beta_deg": 70.0, "lane_margin_m": 0.3}
    ref_c, ref_d = ref_estimate_floor_square(depth, points_fn, **kw)
    for gf in (grid_fn, None):  # the ray-table grid projection and the generic full-image one
        c, diag = estimate_floor_square(depth, points_fn, grid_fn=gf, **kw)
        np.testing.assert_allclose(c, ref_c, atol=1e-9)
        assert diag == ref_d
    params = scene_params(ref_c, beta_deg=70, lateral_margin_m=0, height_min_m=-0.05, height_max_m=2.2,
                          z_min_m=0.5, z_max_m=4.5)
    ref_lane = ref_lane_width_from_motion(depth, points_fn, params, 0.15)
    assert ref_lane is not None
    for gf in (grid_fn, None):
        assert lane_width_from_motion(depth, points_fn, params, 0.15, grid_fn=gf) == pytest.approx(ref_lane, abs=1e-12)
    ir = tr.ir[idx]
    np.testing.assert_array_equal(static_reflectors(ir, 30000, 0.5), ref_static_reflectors(ir, 30000, 0.5))
    assert static_reflectors(np.zeros((4, 20, 20), np.uint16), 30000).shape == (0, 3)
    # many irregular blobs, the same in every frame (16-bit labels give the 32-bit labels' stats)
    rng = np.random.default_rng(4)
    many = np.repeat((rng.random((1, 60, 80)) < 0.3).astype(np.uint16) * 40000, 4, axis=0)
    want = ref_static_reflectors(many, 30000, 0.5)
    assert len(want) > 50
    np.testing.assert_array_equal(static_reflectors(many, 30000, 0.5), want)


def test_nanmedian_frames_equals_numpy() -> None:
    rng = np.random.default_rng(3)
    for k in (1, 2, 3, 8, 9):
        for d in (rng.integers(500, 4500, (k, 30, 40)).astype(np.float64), rng.normal(2000.0, 300.0, (k, 30, 40))):
            d[rng.random(d.shape) < 0.3] = np.nan
            d[:, 0, 0] = np.nan  # a pixel without any valid frame
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                want = np.nanmedian(d, axis=0)
            assert np.array_equal(_nanmedian_frames(d), want, equal_nan=True)
