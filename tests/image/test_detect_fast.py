"""kernel-cluster speed-ups keep the candidates: batched thresholds, inlined Eq. 1 fits, bincount
histograms, surface depths grouped by window size.

The reference below is the detector as it was before the speed-ups (version 1.1 code, plus the
one change of version 1.2: OpenCV's RNG seeded before each frame's fits, without which FitEllipse
on a degenerate contour is not reproducible), kept as a slow test helper. The fast detector must
give the same blobs, bit for bit, on simulated walks with and without a walkway ROI.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from kinegait.stages.clean.walkway_roi import WalkwayRoi
from kinegait.stages.common.blobs import (
    blob_points_fast,
    grow,
    on_static_reflector,
    roi_image_box,
    scene_roi_params,
    surface_depth_many,
)
from kinegait.stages.common.synthetic_markers import WalkerSpec, synth_trial
from kinegait.stages.common.walkway import roi_contains
from kinegait.stages.detect.kernel_cluster import (
    KernelCluster,
    adaptive_threshold,
    circle_offsets,
    circle_significant_values,
    detect_chunk,
    eq1_centroid,
    intensity_centroid,
    kernel_cluster_merge,
    split_touching,
)

from kinegait.artifacts import Frames
from kinegait.stage import StageContext
from kinegait.trial import KINECT_V2_DEFAULT_INTRINSICS, Intrinsics, TrialInfo


# ------------------------------------------------------------------ slow reference (version 1.1)
def ref_circle_significant_values(ir, centres_vu, r_max, n_bins=16, frame_idx=None):
    h, w = ir.shape[-2:]
    if ir.ndim == 2:
        ir = ir[None]
        frame_idx = None
    fi = np.zeros(len(centres_vu), np.int64) if frame_idx is None else np.asarray(frame_idx, np.int64)
    c = np.asarray(centres_vu, np.int64).reshape(-1, 2)
    out = np.zeros((len(c), r_max), np.float64)
    if len(c) == 0:
        return out
    bin_w = 65536.0 / n_bins
    for n, off in enumerate(circle_offsets(r_max)):
        vv = np.clip(c[:, 0:1] + off[None, :, 0], 0, h - 1)
        uu = np.clip(c[:, 1:2] + off[None, :, 1], 0, w - 1)
        vals = ir[fi[:, None], vv, uu].astype(np.float64)  # (seeds, points)
        bins = np.minimum((vals / bin_w).astype(np.int64), n_bins - 1)
        onehot = bins[..., None] == np.arange(n_bins)  # (seeds, points, bins)
        counts = onehot.sum(axis=1)
        best = counts.argmax(axis=1)
        sel = bins == best[:, None]
        out[:, n] = (vals * sel).sum(axis=1) / np.maximum(sel.sum(axis=1), 1)
    return out


def ref_surface_depth_many(depth_mm: np.ndarray, centres_uv: np.ndarray, half_px: np.ndarray | int,
                       lo_mm: float = 500.0, hi_mm: float = 4500.0, quantile: float = 0.25,
                       frame_idx: np.ndarray | None = None) -> np.ndarray:
    c = np.rint(np.asarray(centres_uv, np.float64)).astype(np.int64).reshape(-1, 2)
    n = len(c)
    if n == 0:
        return np.zeros(0)
    half = np.broadcast_to(np.asarray(half_px, np.int64), (n,))
    hm = int(half.max())
    off = np.arange(-hm, hm + 1)
    h, w = depth_mm.shape[-2:]
    vv = c[:, 1, None, None] + off[None, :, None]
    uu = c[:, 0, None, None] + off[None, None, :]
    inside = (vv >= 0) & (vv < h) & (uu >= 0) & (uu < w)
    inside &= (np.abs(off)[None, :, None] <= half[:, None, None]) & (np.abs(off)[None, None, :] <= half[:, None, None])
    if depth_mm.ndim == 3:
        fi = np.zeros(n, np.int64) if frame_idx is None else np.asarray(frame_idx, np.int64)
        vals = depth_mm[fi[:, None, None], np.clip(vv, 0, h - 1), np.clip(uu, 0, w - 1)].astype(np.float64)
    else:
        vals = depth_mm[np.clip(vv, 0, h - 1), np.clip(uu, 0, w - 1)].astype(np.float64)
    ok = inside & (vals > lo_mm) & (vals <= hi_mm)
    vals = np.where(ok, vals, np.inf).reshape(n, -1)
    vals.sort(axis=1)
    cnt = ok.reshape(n, -1).sum(axis=1)
    idx = np.clip(np.floor(quantile * (cnt - 1)).astype(np.int64), 0, vals.shape[1] - 1)
    out = vals[np.arange(n), idx]
    return np.where(cnt > 0, out, np.nan)


def ref_roi_filter(dc, uv_crop, half_px, roi, k, offset_uv, pixel_offset_px, full_shape, frame_idx=None,
                   quantile=0.1):
    z_mm = ref_surface_depth_many(dc, uv_crop, half_px, frame_idx=frame_idx, quantile=quantile)
    if roi is None:
        return z_mm, np.ones(len(uv_crop), bool)
    uv = uv_crop + np.asarray(offset_uv, np.float64)
    pts = blob_points_fast(uv, z_mm / 1000.0, k, pixel_offset_px, full_shape)
    return z_mm, roi_contains(roi, pts) & ~on_static_reflector(roi, uv)


def ref_float_marker_surface(dc, uv, half, z_mm, inside, roi, k, offset_uv, cfg, full, frame_idx):
    z_mm, inside = z_mm.copy(), inside.copy()
    retry = np.flatnonzero(~inside & ~on_static_reflector(roi, uv + np.asarray(offset_uv, np.float64)))
    if len(retry) == 0:
        return z_mm, inside
    z2, in2 = ref_roi_filter(dc, uv[retry], half[retry] + cfg.float_window_px, roi, k, offset_uv,
                             cfg.pixel_offset_px, full, frame_idx[retry])
    take = retry[in2]
    z_mm[take] = z2[in2]
    inside[take] = True
    return z_mm, inside


def ref_detect_chunk(ir: np.ndarray, depth_mm: np.ndarray, cfg, k: Intrinsics,
                 roi: dict | None, crop: tuple[int, int, int, int]) -> tuple[list[list], np.ndarray]:
    u0, v0, u1, v1 = crop
    irc = ir[:, v0:v1, u0:u1]
    dc = depth_mm[:, v0:v1, u0:u1]
    n = ir.shape[0]
    full = ir.shape[1:]
    # (1) seeds and the adaptive threshold T
    seeds_f, seeds_b = [], []
    for t in range(n):
        seed = (irc[t] >= cfg.seed_threshold_counts).view(np.uint8)
        cs, _ = cv2.findContours(seed, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        for c in cs:
            seeds_b.append(cv2.boundingRect(c))
            seeds_f.append(t)
    thr = np.full(n, np.nan)
    if seeds_b:
        boxes = np.asarray(seeds_b)
        fi = np.asarray(seeds_f)
        cen_vu = np.stack([boxes[:, 1] + boxes[:, 3] // 2, boxes[:, 0] + boxes[:, 2] // 2], axis=1)
        half = np.minimum(np.maximum(boxes[:, 2], boxes[:, 3]) // 2, cfg.max_window_half_px) + cfg.roi_window_px
        _, inside = ref_roi_filter(dc, cen_vu[:, ::-1].astype(np.float64), half, roi, k, (u0, v0),
                               cfg.pixel_offset_px, full, fi)
        kappa = ref_circle_significant_values(irc, cen_vu[inside], cfg.circle_count, cfg.histogram_bins, fi[inside])
        _, kappa_m, a_m = adaptive_threshold(kappa, kappa_mean=cfg.kappa_mean, ratio=cfg.edge_ratio)
        fin = fi[inside]
        wsum = np.bincount(fin, a_m, minlength=n)
        ksum = np.bincount(fin, a_m * kappa_m, minlength=n)
        with np.errstate(invalid="ignore", divide="ignore"):
            thr = np.where(wsum > 0, ksum / wsum, np.nan)
    thr = np.where(np.isfinite(thr), thr, float(cfg.fallback_threshold_counts))
    thr = np.clip(thr, cfg.min_threshold_counts, 65535).astype(np.float64)
    # (2) contours of the blob filter's binary image, (3) Eq. 1 centroids
    approx = cv2.CHAIN_APPROX_NONE if cfg.contour_approx == "none" else cv2.CHAIN_APPROX_SIMPLE
    uvs, areas, npts, frm, split = [], [], [], [], []
    for t in range(n):
        binary = (irc[t] >= thr[t]).view(np.uint8)
        contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, approx)
        cv2.setRNGSeed(cfg.rng_seed)  # version 1.2 (the only change of outputs)
        for c in contours:
            x, y, w, h = cv2.boundingRect(c)
            if w * h > cfg.max_area_px:
                continue
            axes: list[float] = []
            got = eq1_centroid(c, dc[t], ellipse_min_points=cfg.ellipse_min_points,
                               single_point_fitdepth=cfg.single_point_fitdepth, axes_out=axes)
            if got is None:
                continue
            # pixel count by Pick's theorem (interior + boundary / 2 + 1), exact for CHAIN_APPROX_NONE
            area = float(cv2.contourArea(c)) + len(c) / 2.0 + 1.0
            # the fitted ellipse pre-selects elongated blobs (cheap); the pixel moments decide
            two = (split_touching(binary[y:y + h, x:x + w], cfg.split_elongation)
                   if cfg.split_elongation > 0 and axes and max(axes) >= 1.45 * max(min(axes), 1e-6) else None)
            if two is not None:  # two touching markers: two candidates the kernel filter keeps apart
                for q in two:
                    uvs.append((float(q[0] + x), float(q[1] + y)))
                    areas.append(area / 2)
                    npts.append(len(c))
                    frm.append(t)
                    split.append(True)
                continue
            if cfg.centroid_refine == "intensity":
                got = intensity_centroid(irc[t], grow((x, y, x + w, y + h), 1, binary.shape), thr[t] / 2)
            uvs.append(got)
            areas.append(area)
            npts.append(len(c))
            frm.append(t)
            split.append(False)
    out: list[list] = [[] for _ in range(n)]
    if not uvs:
        return out, thr
    uv = np.asarray(uvs, np.float64)
    area = np.asarray(areas)
    n_points = np.asarray(npts)
    frm_a = np.asarray(frm)
    split_a = np.asarray(split, bool)
    # (4) kernel cluster filter, per frame (the halves of a split blob are not merged again)
    if cfg.kernel_radius_px > 0:
        parts = []
        for t in np.unique(frm_a):
            sel = (frm_a == t) & ~split_a
            m_uv, m_a, m_p = kernel_cluster_merge(uv[sel], area[sel], cfg.kernel_radius_px, n_points[sel])
            parts.append((m_uv, m_a, m_p, np.full(len(m_a), t), np.zeros(len(m_a), bool)))
            sp = (frm_a == t) & split_a
            if sp.any():  # the halves stay in order: pairs are adjacent
                parts.append((uv[sp], area[sp], n_points[sp], np.full(int(sp.sum()), t), np.ones(int(sp.sum()), bool)))
        split_a = np.concatenate([p[4] for p in parts])
        uv = np.concatenate([p[0] for p in parts])
        area = np.concatenate([p[1] for p in parts])
        n_points = np.concatenate([p[2] for p in parts])
        frm_a = np.concatenate([p[3] for p in parts])
    r_eq = np.sqrt(area / np.pi)
    half = np.minimum(np.ceil(r_eq).astype(np.int64), cfg.max_window_half_px) + cfg.roi_window_px
    z_mm, inside = ref_roi_filter(dc, uv, half, roi, k, (u0, v0), cfg.pixel_offset_px, full, frm_a)
    if roi is not None and cfg.float_window_px > 0 and not inside.all():
        # (4b) a marker on a wand or at the silhouette can have only background around it: the
        # nearest surface of a wider window (the limb it is fixed to) stands in
        z_mm, inside = ref_float_marker_surface(dc, uv, half, z_mm, inside, roi, k, (u0, v0), cfg, full, frm_a)
    has_z = np.isfinite(z_mm)
    with np.errstate(invalid="ignore", divide="ignore"):
        r_exp = k.fx * cfg.marker_diameter_m / 2 / (z_mm / 1000.0)
        ratio = (r_eq + 0.5) / (r_exp + 0.5)  # +0.5 px: pixel quantisation of tiny discs
        size_ok = (ratio >= cfg.min_radius_ratio) & (ratio <= cfg.max_radius_ratio)
        score = np.where(has_z, np.exp(-np.abs(np.log(ratio))), 0.5)
    keep = np.where(has_z, inside & size_ok, not cfg.require_depth)
    # a split whose halves are too small for a marker at their depth was one partly covered
    # marker (a half disc is elongated too): the two halves become one candidate again
    halves = np.flatnonzero(split_a)
    first, second = halves[0::2], halves[1::2]
    with np.errstate(invalid="ignore"):
        undo = (ratio[first] < cfg.split_min_radius_ratio) | (ratio[second] < cfg.split_min_radius_ratio)
    if undo.any():
        a_i, b_i = first[undo], second[undo]
        wa, wb = area[a_i], area[b_i]
        uv[a_i] = (uv[a_i] * wa[:, None] + uv[b_i] * wb[:, None]) / (wa + wb)[:, None]
        r_eq[a_i] = np.sqrt((wa + wb) / np.pi)
        with np.errstate(invalid="ignore", divide="ignore"):
            ra = (r_eq[a_i] + 0.5) / (r_exp[a_i] + 0.5)
            score[a_i] = np.where(has_z[a_i], np.exp(-np.abs(np.log(ra))), 0.5)
            keep[a_i] = np.where(has_z[a_i], inside[a_i] & (ra >= cfg.min_radius_ratio) & (ra <= cfg.max_radius_ratio),
                                 not cfg.require_depth)
        keep[b_i] = False
    for i in np.flatnonzero(keep):
        out[frm_a[i]].append((float(uv[i, 0] + u0), float(uv[i, 1] + v0), float(r_eq[i]), float(score[i]),
                              int(n_points[i])))
    return out, thr



# ------------------------------------------------------------------------------------- tests
@pytest.fixture(scope="module")
def walks():
    """Simulated walks (IR, depth in mm) with their walkway ROI from the clean stage."""
    out = []
    for seed, n, dist in ((1, 40, 2.5), (2, 33, 3.0), (7, 36, 2.2)):
        tr = synth_trial(WalkerSpec(n_frames=n, seed=seed, distance_m=dist))
        info = TrialInfo(trial_id=f"s{seed}")
        frames = Frames(ir=tr.ir, depth=tr.depth, timestamp_us=tr.timestamp_us)
        scene = WalkwayRoi(WalkwayRoi.Config()).run(StageContext(trial=info), frames=frames)["scene"]
        out.append((info, frames, scene))
    return out


def _same(a, b) -> None:
    assert len(a) == len(b)
    for fa, fb in zip(a, b, strict=True):
        assert fa == fb  # exact floats


@pytest.mark.parametrize("variant", [{}, {"contour_approx": "simple", "kappa_mean": "inner"},
                                     {"centroid_refine": "intensity", "kernel_radius_px": 0.0},
                                     {"split_elongation": 0.0, "float_window_px": 0, "ellipse_min_points": 5}])
@pytest.mark.parametrize("with_roi", [True, False])
def test_detect_chunk_equals_reference(walks, variant, with_roi) -> None:
    # the reference predates version 1.4's area split and reflector depth test: both off
    cfg = KernelCluster.Config(**{"split_area_ratio": 0.0, "reflector_depth_margin_mm": 0.0, **variant})
    n_blobs = 0
    for info, frames, scene in walks:
        k = info.intrinsics
        roi = scene_roi_params(scene) if with_roi else None
        h, w = frames.ir.shape[1:]
        crop = roi_image_box(roi, k, (h, w), cfg.pixel_offset_px) if roi is not None else (0, 0, w, h)
        for a in range(0, frames.ir.shape[0], 16):
            ir, depth = frames.ir[a:a + 16], frames.depth[a:a + 16]
            got, thr = detect_chunk(ir, depth, cfg, k, roi, crop)
            cv2.setRNGSeed(12345)  # whatever ran before: the fits are seeded per frame
            cv2.fitEllipse(np.array([[0, 0], [1, 1], [2, 2], [3, 3], [2, 2], [1, 1]], np.float32))
            want, want_thr = ref_detect_chunk(ir, depth, cfg, k, roi, crop)
            assert np.array_equal(thr, want_thr)
            _same(got, want)
            n_blobs += sum(len(f) for f in got)
    assert n_blobs > 100  # the walks do give candidates


def test_degenerate_contour_is_reproducible() -> None:
    """A 1-px line blob (FitEllipse on collinear points, perturbed by OpenCV's RNG) gives one answer."""
    ir = np.zeros((1, 40, 60), np.uint16)
    for u, v in ((42 - 20, 10), (43 - 20, 11), (43 - 20, 12), (43 - 20, 13)):
        ir[0, v, u] = 60000
    depth = np.zeros((1, 40, 60), np.uint16)
    cfg = KernelCluster.Config(require_depth=False, kernel_radius_px=0.0, split_elongation=0.0)
    runs = []
    for seed in (1, 2, 3):
        cv2.setRNGSeed(seed)
        runs.append(detect_chunk(ir, depth, cfg, KINECT_V2_DEFAULT_INTRINSICS, None, (0, 0, 60, 40))[0])
    assert len(runs[0][0]) == 1 and runs[0] == runs[1] == runs[2]


def test_surface_depth_many_equals_reference() -> None:
    rng = np.random.default_rng(0)
    depth = rng.integers(0, 5000, (3, 50, 60)).astype(np.uint16)
    depth[:, 10:20, 10:20] = 0  # a hole
    uv = rng.uniform(-3, 62, (200, 2))
    uv[:5] = [[15, 15], [0, 0], [59, 49], [14.6, 15.4], [30, 30]]
    half = rng.integers(0, 12, 200)
    fi = rng.integers(0, 3, 200)
    for q in (0.1, 0.25, 0.5):
        want = ref_surface_depth_many(depth, uv, half, frame_idx=fi, quantile=q)
        assert np.array_equal(surface_depth_many(depth, uv, half, frame_idx=fi, quantile=q), want, equal_nan=True)
        assert np.isfinite(want).sum() > 150
        for d in (depth.astype(np.float32) + 0.25, depth.astype(np.float64)):  # float depth: no integer sort
            assert np.array_equal(surface_depth_many(d, uv, half, frame_idx=fi, quantile=q),
                                  ref_surface_depth_many(d, uv, half, frame_idx=fi, quantile=q), equal_nan=True)
        assert np.array_equal(surface_depth_many(depth[1], uv, 4, quantile=q),
                              ref_surface_depth_many(depth[1], uv, 4, quantile=q), equal_nan=True)
    assert surface_depth_many(depth, np.zeros((0, 2)), 3).shape == (0,)


def test_circle_significant_values_equals_reference() -> None:
    rng = np.random.default_rng(1)
    ir = rng.integers(0, 65536, (4, 40, 50)).astype(np.uint16)
    ir[:, 10:30, 10:30] = rng.choice([300, 40000, 65535], (4, 20, 20))  # ties between bins
    c = rng.integers(0, 40, (60, 2))
    fi = rng.integers(0, 4, 60)
    for bins in (8, 16):
        assert np.array_equal(circle_significant_values(ir, c, 5, bins, fi), ref_circle_significant_values(ir, c, 5, bins, fi))
    assert np.array_equal(circle_significant_values(ir[0], c, 4), ref_circle_significant_values(ir[0], c, 4))


def test_take_pixels_equals_fancy_indexing() -> None:
    """The flat take on a crop's memory gives what multi-index fancy indexing gives, for contiguous
    stacks, strided crops (as the detectors pass them), reversed views and single images."""
    from kinegait.stages.common.depth_restore import take_pixels

    rng = np.random.default_rng(3)
    full = rng.integers(0, 65536, (5, 40, 50)).astype(np.uint16)
    fi = rng.integers(0, 3, (30, 1, 1))
    for a in (full, full[1:4, 5:33, 7:41], full[::-1, ::2, 3:], full[:, 4:20, 9:30].astype(np.float64)):
        h, w = a.shape[1:]
        vv = rng.integers(0, h, (30, 4, 1))
        uu = rng.integers(0, w, (30, 1, 4))
        assert np.array_equal(take_pixels(a, fi, vv, uu), a[fi, vv, uu])
        assert np.array_equal(take_pixels(a[2], None, vv, uu), a[2][vv, uu])


def test_pack_blobs_equals_element_by_element() -> None:
    """The vectorised packing gives the slots the loop over blobs gave (best scores kept, casts)."""
    from kinegait.stages.common.blobs import pack_blobs

    rng = np.random.default_rng(4)
    per = [[(float(u), float(v), float(r), float(s), int(c)) for u, v, r, s, c in
            zip(*rng.uniform(0, 500, (3, n)), rng.random(n), rng.integers(1, 300, n), strict=True)]
           for n in (0, 3, 30, 24, 1, 0)]
    got = pack_blobs(per, np.arange(6.0), 24)
    cen = np.full((6, 24, 2), np.nan, np.float32)
    rad = np.full((6, 24), np.nan, np.float32)
    score = np.zeros((6, 24), np.float32)
    ncont = np.zeros((6, 24), np.int16)
    for t, lst in enumerate(per):
        for j, (u, v, r, s, c) in enumerate(sorted(lst, key=lambda b: -b[3])[:24] if len(lst) > 24 else lst):
            cen[t, j], rad[t, j], score[t, j], ncont[t, j] = (u, v), r, s, c
    assert np.array_equal(np.asarray(got.centroid_px), cen, equal_nan=True)
    assert np.array_equal(np.asarray(got.radius_px), rad, equal_nan=True)
    assert np.array_equal(np.asarray(got.score), score) and np.array_equal(np.asarray(got.n_contours), ncont)
    assert np.isfinite(cen[2, :, 0]).all() and not np.isfinite(cen[0, :, 0]).any()


def test_at_least_equals_numpy_comparison() -> None:
    """cv2.compare against ceil(level) marks the pixels numpy's >= marks (uint16 and other images)."""
    from kinegait.stages.detect.kernel_cluster import at_least

    rng = np.random.default_rng(7)
    img = rng.integers(0, 65536, (40, 60)).astype(np.uint16)
    img[0, :4] = [0, 12345, 12346, 65535]
    crop = img[3:30, 5:50]  # a strided view, as the detector passes it
    for level in (0.0, -3.0, 12345.0, 12345.5, 12345.0001, 30000, 65534.2, 65535.0, 70000.0):
        for a in (img, crop, img.astype(np.float32) + 0.25):
            got = at_least(a, level)
            assert got.dtype == np.uint8 and got.shape == a.shape
            assert np.array_equal(got > 0, a >= level)
