"""Detect stage of the method: blob filter, contours, ellipse/rectangle fits, kernel cluster filter.

Paper, Section II-B, in four parts:

1. **Blob filter** with the adaptive threshold T: seeds are the components of ``IR >= seed``;
   around each seed centre the concentric circles C(R_n), n = 1..R_marker, are sampled; a
   histogram filter gives each circle's significant value kappa_n (the mean of the most
   populated histogram bin); kappa_m is the mean of the kappa_n; i_m is the smallest i with
   kappa_i / kappa_{i+1} > 2 (the marker's edge) and A_m = sum_{j <= i_m} R_j; T is the mean of
   the kappa_m weighted by A_m / sum_l A_l over the seeds inside the walkway (floor square) ROI.
2. **Contours** of ``IR >= T`` (Suzuki-Abe, ``cv2.findContours``, outer contours only, so a
   dark-core / bright-rim marker gives one blob).
3. **Centroid, Eq. 1**, by the number n of contour points: n > 5 FitEllipse; 3 <= n <= 5
   FitMinRect; n = 2 the mean of the two points when FitDepth(Grow(delta = 3)) = 1; n = 1 the
   point itself when FitDepth(Grow(delta = 2)) = 0 (Eq. 2 Grow, Eq. 3 FitDepth, tau = 0).
3b. **Touching markers** (ours): two markers whose image discs touch (the far foot's ankle and
   heel, knees crossing) give one contour; a blob elongated beyond ``split_elongation`` is split
   into two candidates by its pixel moments (:func:`split_touching`). A split whose halves are too
   small for a marker at their depth is undone; since version 1.3 the re-merged candidate is
   tested (ROI, depth) at its own position, not the first half's (``split_undo_retest``).
3c. **Markers cut by the border** (ours, version 1.3, a step beyond the paper): the Eq. 1 fit of
   a disc clipped at the border of the processed image (the image, or the walkway crop) gives the
   centre of its visible part, shifted inwards by up to a radius. A circle is fitted (algebraic,
   Kasa) to the contour points that are not on the border, its radius from the arc itself, and
   its centre is used when the fit is well conditioned (enough points off one line, a radius
   consistent with the blob's extent, a centre moved towards the cut by at most 1.5 radii:
   :func:`border_circle_centre`); otherwise, and with ``border_centre="centroid"``, the Eq. 1
   centroid stays. The blob's area (size check, merging) is the visible part's, as before.
3d. **Markers merged by area** (ours, version 1.4): two or three markers whose discs overlap (a
   heel passing the other foot's toe, the ankle and heel with the other toe) make one blob that
   is too round for 3b but too large for one marker at its depth. A candidate that is one
   contour's own (not split, not merged by the kernel filter) with the radius ratio of the size
   check (r_eq + 0.5) / (r_exp + 0.5) >= ``split_area_ratio`` is two markers, >=
   ``split_area_ratio3`` three; its pixels are split by k-means (:func:`split_kmeans`; the discs
   are saturated, so the IR values hold no peaks) and each piece, with its pixel count as area,
   is tested (ROI, depth, size) like any candidate. The merged candidate gives way when a piece
   passes. On the development cohort single markers reach 1.36, two merged 1.45-1.56, three
   1.81-1.85. Since version 1.5 a floating candidate (its window's surface more than
   ``split_float_gap_mm`` behind the nearest surface of the window ``float_window_px`` wider: a
   wand marker seen against the background, whose own depth is the background's) is judged at
   that nearer surface, its limb (:func:`split_ratio`): at the background's depth one wand marker
   looked like two (the render of a walk with thigh wands: ratio 1.44-1.55, split into halves
   0.9 radii apart, one of them taken by another label).
4. **Kernel cluster filter**: candidates closer than ``kernel_radius_px`` are one marker
   (fragments of a partly occluded disc) and are merged (area-weighted); clusters whose
   equivalent radius disagrees with a marker of ``marker_diameter_m`` at the surface depth, or
   which lie outside the walkway ROI, are rejected.
4b. **Floating markers** (ours, version 1.1): a candidate whose surface lies outside the ROI is
   retried with a window ``float_window_px`` wider (a wand marker sees only background around
   it; its limb is a few pixels away) before it is rejected (:func:`float_marker_surface`).
4c. **Markers in front of a static reflector** (ours, version 1.4): the clean stage lists the
   reflective scene objects; a candidate on one's pixels was always rejected, so a knee, hip or
   shoulder marker passing in front of a (then hidden) reflector on the wall was lost. Now such a
   candidate is the reflector only when the median depth of its window is not nearer than the
   reflector's own surface (:func:`reflector_background_mm`, the farthest over the chunk) by
   ``reflector_depth_margin_mm``, or it lies within ``reflector_centre_px`` of the reflector's
   centre (:func:`on_reflector`).

Readings of ambiguous text (each alternative is a Config option):

* "contours" in Eq. 1 is read as the number of *contour points* (OpenCV's FitEllipse needs at
  least 5 points, FitMinRect 3; the thresholds match those limits), ``ellipse_min_points``;
  the paper says "> 5", OpenCV would allow 5.
* kappa_m: the mean over all circles n = 1..R_marker (``kappa_mean="all"``; it lies between the
  marker and background levels, as a threshold should) or only over the circles inside the
  marker edge, n <= i_m (``"inner"``).
* The single-point rule literally requires FitDepth = 0 (no valid depth next to the pixel: a
  reflector whose depth hole is wider than its IR blob; a hot pixel on a surface is rejected);
  ``single_point_fitdepth=1`` accepts single points on a valid surface instead.
* A seed without a sharp edge (no ratio > 2) gets A_m = 0 and does not weight T.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import lru_cache
from typing import Any, Literal

import cv2
import numpy as np
from kinegait.stages.common.blobs import (
    blob_points_fast,
    border_circle_centre,
    fit_depth,
    grow,
    pack_blobs,
    reflector_background_mm,
    roi_image_box,
    scene_roi_params,
    static_reflector_hits,
    static_reflectors_px,
    surface_depth_many,
)
from kinegait.stages.common.depth_restore import take_pixels
from kinegait.stages.common.walkway import roi_contains
from pydantic import Field, field_validator, model_validator

from kinegait.artifacts import Artifact, Blobs, Frames, Scene
from kinegait.stage import DetectStage, StageConfig, StageContext
from kinegait.trial import Intrinsics

__all__ = ["KernelCluster", "adaptive_threshold", "circle_offsets", "circle_significant_values", "eq1_centroid",
           "kernel_cluster_merge", "split_kmeans", "split_touching"]


@lru_cache(maxsize=16)
def circle_offsets(r_max: int) -> tuple[np.ndarray, ...]:
    """Integer pixel offsets (dv, du) of the circles C(R_n), n = 1..r_max (ring |d| rounded to n)."""
    rng = np.arange(-r_max - 1, r_max + 2)
    dv, du = np.meshgrid(rng, rng, indexing="ij")
    dist = np.rint(np.hypot(dv, du)).astype(int)
    return tuple(np.stack([dv[dist == n], du[dist == n]], axis=1) for n in range(1, r_max + 1))


def circle_significant_values(ir: np.ndarray, centres_vu: np.ndarray, r_max: int, n_bins: int = 16,
                              frame_idx: np.ndarray | None = None) -> np.ndarray:
    """kappa_n (n_seeds, r_max): per seed and circle, the mean of the most populated histogram bin, counts.

    The "histogram filter": values on the circle are binned over 0..65535 in ``n_bins`` bins; the
    significant value is the mean of the values in the fullest bin (robust to a few outliers).
    ``ir`` is one image (H, W) or a stack (F, H, W) with ``frame_idx`` (n_seeds,).
    """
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
        vals = take_pixels(ir, fi[:, None], vv, uu).astype(np.float64)  # (seeds, points)
        bins = np.minimum((vals / bin_w).astype(np.int64), n_bins - 1)
        rows = np.arange(len(c))[:, None] * n_bins
        counts = np.bincount((rows + bins).ravel(), minlength=len(c) * n_bins).reshape(len(c), n_bins)
        best = counts.argmax(axis=1)  # the first fullest bin, as before
        sel = bins == best[:, None]
        out[:, n] = (vals * sel).sum(axis=1) / np.maximum(sel.sum(axis=1), 1)
    return out


def adaptive_threshold(kappa: np.ndarray, radii: np.ndarray | None = None, kappa_mean: str = "all",
                       ratio: float = 2.0) -> tuple[float, np.ndarray, np.ndarray]:
    """The adaptive threshold T from kappa_n (seeds, R): returns (T, kappa_m, A_m); T NaN without edges.

    i_m = smallest i with kappa_i / kappa_{i+1} > ``ratio``; A_m = sum_{j<=i_m} R_j; T = sum_m
    kappa_m A_m / sum_l A_l.
    """
    k = np.asarray(kappa, np.float64)
    m, r = k.shape if k.ndim == 2 else (0, 0)
    if m == 0 or r < 2:
        return float("nan"), np.zeros(m), np.zeros(m)
    radii = np.arange(1, r + 1, dtype=np.float64) if radii is None else np.asarray(radii, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        edge = k[:, :-1] / np.maximum(k[:, 1:], 1.0) > ratio  # (m, r-1): edge between circle i and i+1
    has = edge.any(axis=1)
    i_m = np.where(has, edge.argmax(axis=1) + 1, 0)  # 1-based index of the last inner circle
    cum = np.concatenate([[0.0], np.cumsum(radii)])
    a_m = cum[i_m]
    if kappa_mean == "inner":
        mask = np.arange(1, r + 1)[None, :] <= np.maximum(i_m, 1)[:, None]
        kappa_m = (k * mask).sum(axis=1) / mask.sum(axis=1)
    else:
        kappa_m = k.mean(axis=1)
    if a_m.sum() <= 0:
        return float("nan"), kappa_m, a_m
    return float((kappa_m * a_m).sum() / a_m.sum()), kappa_m, a_m


def eq1_centroid(contour: np.ndarray, depth_mm: np.ndarray, *, ellipse_min_points: int = 6,
                 single_point_fitdepth: int = 0, depth_lo_mm: float = 500.0,
                 depth_hi_mm: float = 4500.0, axes_out: list | None = None) -> tuple[float, float] | None:
    """Eq. 1: the centroid (u, v) of one outer contour (N, 1, 2) by its number of points; None = rejected.

    ``axes_out``, when given, receives the fitted ellipse's axis lengths (FitEllipse case only).
    """
    pts = contour.reshape(-1, 2).astype(np.float32)
    n = len(pts)
    if n >= ellipse_min_points and n >= 5:
        (cu, cv), axes, _ = cv2.fitEllipse(pts)
        if axes_out is not None:
            axes_out.extend(axes)
        return float(cu), float(cv)
    if n >= 3:
        (cu, cv), _, _ = cv2.minAreaRect(pts)
        return float(cu), float(cv)
    x, y, w, h = cv2.boundingRect(pts)
    box = (x, y, x + w, y + h)
    if n == 2:
        if fit_depth(depth_mm, grow(box, 3, depth_mm.shape), depth_lo_mm, depth_hi_mm) == 1:
            m = pts.mean(axis=0)
            return float(m[0]), float(m[1])
        return None
    if n == 1:
        if fit_depth(depth_mm, grow(box, 2, depth_mm.shape), depth_lo_mm, depth_hi_mm) == single_point_fitdepth:
            return float(pts[0, 0]), float(pts[0, 1])
        return None
    return None


def split_touching(binary_box: np.ndarray, min_elongation: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Two centres (u, v) in box pixels of a blob that is two touching marker discs, else None.

    From the pixel moments of the blob (binary box (h, w)): two equal discs of radius r whose
    centres are D apart have the variances lambda_1 = r^2 / 4 + D^2 / 4 along the line of
    centres and lambda_2 = r^2 / 4 across it, so a blob with elongation sqrt(lambda_1 / lambda_2)
    >= ``min_elongation`` is split into the centres mean +- sqrt(lambda_1 - lambda_2) e_1.
    (A single disc has elongation 1; a partly occluded one stays well below 1.7.)
    """
    m = cv2.moments(binary_box, True)
    if m["m00"] < 4:
        return None
    cu, cv = m["m10"] / m["m00"], m["m01"] / m["m00"]
    a, b, c = m["mu20"] / m["m00"], m["mu11"] / m["m00"], m["mu02"] / m["m00"]
    half_tr, det = 0.5 * (a + c), a * c - b * b
    disc = np.sqrt(max(half_tr * half_tr - det, 0.0))
    l1, l2 = half_tr + disc, max(half_tr - disc, 1e-6)
    if np.sqrt(l1 / max(l2, 1.0 / 12.0)) < min_elongation:  # 1/12: variance of one pixel row
        return None
    ang = 0.5 * np.arctan2(2 * b, a - c)
    off = np.sqrt(max(l1 - l2, 0.0)) * np.array([np.cos(ang), np.sin(ang)])
    centre = np.array([cu, cv])
    return centre - off, centre + off


def split_kmeans(mask: np.ndarray, k: int, iters: int = 10) -> tuple[np.ndarray, np.ndarray] | None:
    """Centres (k, 2) (u, v) in box pixels and pixel counts (k,) of k markers merged in one blob.

    Lloyd's k-means of the blob's pixel coordinates (``mask`` (h, w), nonzero = blob), started
    from the two extreme pixels along the principal axis and, for k = 3, the pixel farthest from
    both: deterministic. Saturated marker discs are flat, so the pixels, not the IR values, carry
    the shape. None when the blob has fewer than 2 k pixels or a cluster empties.
    """
    vv, uu = np.nonzero(mask)
    pts = np.stack([uu, vv], axis=1).astype(np.float64)
    if k < 2 or len(pts) < 2 * k:
        return None
    q = pts - pts.mean(axis=0)
    _, evec = np.linalg.eigh(q.T @ q)
    proj = q @ evec[:, -1]
    init = [pts[proj.argmin()], pts[proj.argmax()]]
    for _ in range(k - 2):
        d2 = np.min([((pts - c) ** 2).sum(axis=1) for c in init], axis=0)
        init.append(pts[d2.argmax()])
    cen = np.array(init)
    cnt = np.zeros(k, np.int64)
    for _ in range(iters):
        lab = ((pts[:, None, :] - cen[None, :, :]) ** 2).sum(axis=2).argmin(axis=1)
        cnt = np.bincount(lab, minlength=k)
        if (cnt == 0).any():
            return None
        new = np.stack([np.bincount(lab, pts[:, 0], k), np.bincount(lab, pts[:, 1], k)], axis=1) / cnt[:, None]
        if np.array_equal(new, cen):
            break
        cen = new
    return cen, cnt


def kernel_cluster_merge(uv: np.ndarray, area: np.ndarray, kernel_radius_px: float,
                         n_points: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Merge candidates within ``kernel_radius_px`` (single linkage).

    Returns area-weighted centres, summed areas and summed contour point counts.
    """
    n = len(uv)
    n_points = np.ones(n, np.int64) if n_points is None else np.asarray(n_points)
    if n <= 1:
        return uv.copy(), area.copy(), n_points.copy()
    d = np.hypot(*(uv[:, None, :] - uv[None, :, :]).transpose(2, 0, 1))
    lab = np.arange(n)
    close = d < kernel_radius_px
    changed = True
    while changed:  # label propagation = connected components of the proximity graph
        new = np.where(close, lab[None, :], n).min(axis=1)
        changed = bool((new != lab).any())
        lab = new
    if (lab == np.arange(n)).all():
        return uv.copy(), area.copy(), n_points.copy()
    _groups, inv = np.unique(lab, return_inverse=True)
    wgt = np.maximum(area, 1e-6)
    sw = np.bincount(inv, wgt)
    out_uv = np.stack([np.bincount(inv, wgt * uv[:, 0]) / sw, np.bincount(inv, wgt * uv[:, 1]) / sw], axis=1)
    return out_uv, np.bincount(inv, area), np.bincount(inv, n_points).astype(np.int64)


def _frames_with_close_pairs(uv: np.ndarray, frm: np.ndarray, kernel_radius_px: float) -> np.ndarray:
    """Frames (sorted ``frm`` (N,)) holding two candidates (uv (N, 2) px) closer than the kernel
    radius, by the distance :func:`kernel_cluster_merge` computes: only those frames merge."""
    if len(frm) < 2:
        return np.zeros(0, np.int64)
    frames, inv = np.unique(frm, return_inverse=True)
    pos = np.arange(len(frm)) - np.searchsorted(frm, frm)  # index within its frame
    pad = np.full((len(frames), int(pos.max()) + 1, 2), np.nan)
    pad[inv, pos] = uv
    d = np.hypot(pad[:, :, None, 0] - pad[:, None, :, 0], pad[:, :, None, 1] - pad[:, None, :, 1])
    close = d < kernel_radius_px  # NaN padding: never close
    diag = np.arange(pad.shape[1])
    close[:, diag, diag] = False
    return frames[close.any(axis=(1, 2))]


def kernel_cluster_filter(uv: np.ndarray, area: np.ndarray, n_points: np.ndarray, frm: np.ndarray,
                          split: np.ndarray, kernel_radius_px: float
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Part 4's merge for the candidates of a chunk (uv (N, 2) px, area, contour points, frame
    (sorted), split half): per frame :func:`kernel_cluster_merge` of the candidates not from a
    split (the halves of a split blob are not merged again), followed by the split halves in
    their order (pairs stay adjacent). Frames without a close pair keep their candidates as
    they are, without the merge's per-frame cost. Returns the same five arrays."""
    order = np.lexsort((split, frm))  # stable: per frame the unsplit, then the split, each in order
    uv, area, n_points, frm, split = uv[order], area[order], n_points[order], frm[order], split[order]
    merge = _frames_with_close_pairs(uv[~split], frm[~split], kernel_radius_px)
    if len(merge) == 0:
        return uv, area, n_points, frm, split
    pieces, start = [], 0
    for t in merge.tolist():
        lo = int(np.searchsorted(frm, t))
        hi = lo + int(np.count_nonzero((frm[lo:] == t) & ~split[lo:]))  # the frame's unsplit block
        m_uv, m_a, m_p = kernel_cluster_merge(uv[lo:hi], area[lo:hi], kernel_radius_px, n_points[lo:hi])
        pieces += [(uv[start:lo], area[start:lo], n_points[start:lo], frm[start:lo], split[start:lo]),
                   (m_uv, m_a, m_p.astype(np.int64), np.full(len(m_a), t, np.int64), np.zeros(len(m_a), bool))]
        start = hi
    pieces.append((uv[start:], area[start:], n_points[start:], frm[start:], split[start:]))
    return tuple(np.concatenate([p[i] for p in pieces]) for i in range(5))  # type: ignore[return-value]


def intensity_centroid(ir: np.ndarray, box: tuple[int, int, int, int], floor_counts: float) -> tuple[float, float]:
    """Sub-pixel centroid weighted by IR above ``floor_counts`` within a box (optional refinement)."""
    u0, v0, u1, v1 = box
    win = ir[v0:v1, u0:u1].astype(np.float64) - floor_counts
    win[win < 0] = 0
    s = win.sum()
    if s <= 0:
        return (u0 + u1 - 1) / 2, (v0 + v1 - 1) / 2
    vv, uu = np.mgrid[v0:v1, u0:u1]
    return float((uu * win).sum() / s), float((vv * win).sum() / s)


def on_reflector(roi: dict | None, uv: np.ndarray, dc: np.ndarray, half_px: np.ndarray, frame_idx: np.ndarray | None,
                 offset_uv: tuple[int, int], background_mm: np.ndarray | Callable[[], np.ndarray] | None = None,
                 margin_mm: float = 0.0, centre_px: float = 1.5) -> np.ndarray:
    """True for candidates (uv (N, 2) px, full image) on a static reflector of the clean stage.

    With ``background_mm`` (R,) (:func:`reflector_background_mm`, or a function returning it, called
    only when a candidate needs it) and ``margin_mm`` > 0 (version
    1.4), a candidate is not on the reflector when the median valid depth of its window (``dc``
    crop at ``offset_uv``, half sizes ``half_px``) is nearer than the reflector's own surface by
    more than ``margin_mm`` and its centre lies at least ``centre_px`` from the reflector's: a
    marker on a limb passing in front of the (then hidden) reflector. The median, not the nearest
    surface: a reflector seen next to a passing leg has the leg in part of its window, a marker on
    the leg has the leg in most of it; a reflector seen past a leg covering more than half its
    window still sits at its own centre (the development cohort: within 1 px; the markers lost to
    it before version 1.4 lay 2.1-3.1 px from it).
    """
    hits = static_reflector_hits(roi, uv)
    if background_mm is None or margin_mm <= 0 or not hits.any():
        return np.asarray(hits.any(axis=1))
    refl = static_reflectors_px(roi)
    # only candidates off the reflectors' centres need the depth test (the visible reflectors,
    # in every frame, sit at their centres: no window median for them)
    test = hits & (np.linalg.norm(uv[:, None, :] - refl[None, :, :2], axis=-1) >= centre_px)
    rows = np.flatnonzero(test.any(axis=1))
    if len(rows):
        fi = None if frame_idx is None else np.asarray(frame_idx)[rows]
        z_med = surface_depth_many(dc, uv[rows] - np.asarray(offset_uv, np.float64), np.asarray(half_px)[rows]
                                   if np.ndim(half_px) else half_px, quantile=0.5, frame_idx=fi)
        bg = np.asarray(background_mm() if callable(background_mm) else background_mm, np.float64)
        with np.errstate(invalid="ignore"):
            hits[rows] &= ~(test[rows] & (z_med[:, None] < bg[None, :] - margin_mm))
    return np.asarray(hits.any(axis=1))


def roi_filter(dc: np.ndarray, uv_crop: np.ndarray, half_px: np.ndarray, roi: dict | None, k: Intrinsics,
               offset_uv: tuple[int, int], pixel_offset_px: float, full_shape: tuple[int, int],
               frame_idx: np.ndarray | None = None, quantile: float = 0.1,
               reflector_bg_mm: np.ndarray | Callable[[], np.ndarray] | None = None,
               reflector_margin_mm: float = 0.0, reflector_centre_px: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """Surface depth (mm) of candidates and whether they lie in the walkway ROI, off static reflectors (vectorised).

    The surface is the ``quantile`` of the valid depth around the blob (the nearest surface): a
    marker at the silhouette (posterior heel, shoulder) protrudes beyond the body outline and
    has mostly background around it. ``reflector_*``: see :func:`on_reflector` (``reflector_bg_mm``
    None or ``reflector_margin_mm`` 0: every candidate on a reflector's pixels is rejected).
    """
    z_mm = surface_depth_many(dc, uv_crop, half_px, frame_idx=frame_idx, quantile=quantile)
    if roi is None:
        return z_mm, np.ones(len(uv_crop), bool)
    uv = uv_crop + np.asarray(offset_uv, np.float64)
    pts = blob_points_fast(uv, z_mm / 1000.0, k, pixel_offset_px, full_shape)
    return z_mm, roi_contains(roi, pts) & ~on_reflector(roi, uv, dc, half_px, frame_idx, offset_uv, reflector_bg_mm,
                                                        reflector_margin_mm, reflector_centre_px)


def float_marker_surface(dc: np.ndarray, uv: np.ndarray, half: np.ndarray, z_mm: np.ndarray, inside: np.ndarray,
                         roi: dict, k: Intrinsics, offset_uv: tuple[int, int], cfg, full: tuple[int, int],
                         frame_idx: np.ndarray, refl: dict[str, Any] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Step 4b (version 1.1): surface depth (mm) and ROI test of the candidates outside the walkway ROI
    retried in windows ``cfg.float_window_px`` wider; returns updated copies of ``z_mm`` and ``inside``.

    A marker on a thigh wand, or one protruding from the silhouette, has background (outside the
    ROI) all around its own window, though its limb is a few pixels away. Only candidates whose
    wider window reaches a surface inside the ROI (and off the clean stage's static reflectors)
    are taken back; the size check against that depth follows as for every candidate.
    ``refl``: :func:`roi_filter`'s ``reflector_*`` options (see :func:`on_reflector`; None: every
    candidate on a reflector's pixels is rejected).
    """
    z_mm, inside = z_mm.copy(), inside.copy()
    refl = refl or {}
    # the clean stage's static reflectors stay rejected without a second look
    retry = np.flatnonzero(~inside & ~on_reflector(
        roi, uv + np.asarray(offset_uv, np.float64), dc, half, frame_idx, offset_uv, refl.get("reflector_bg_mm"),
        refl.get("reflector_margin_mm", 0.0), refl.get("reflector_centre_px", 1.5)))
    if len(retry) == 0:
        return z_mm, inside
    z2, in2 = roi_filter(dc, uv[retry], half[retry] + cfg.float_window_px, roi, k, offset_uv, cfg.pixel_offset_px,
                         full, frame_idx[retry], **refl)
    take = retry[in2]
    z_mm[take] = z2[in2]
    inside[take] = True
    return z_mm, inside


def split_ratio(dc: np.ndarray, uv: np.ndarray, r_px: np.ndarray, z_mm: np.ndarray, ratio: np.ndarray,
                frm: np.ndarray, fx_px: float, cfg) -> np.ndarray:
    """Step 3d's radius ratios of candidates (crop px ``uv``, radius ``r_px``, surface ``z_mm``, size-test
    ``ratio``, frames ``frm``), a floating candidate's at its limb's depth (version 1.5).

    A candidate whose window's surface (its nearest 10 %, :func:`roi_filter`) lies more than
    ``cfg.split_float_gap_mm`` behind the nearest surface of the window ``cfg.float_window_px``
    wider has only background around it (a wand marker, a marker off the silhouette): its own depth
    is unknown, and its size is judged at the nearer surface, the limb it is fixed to (a nearer
    depth: a larger expected radius, a smaller ratio). Returns a new array."""
    out = ratio.copy()
    if cfg.split_float_gap_mm <= 0 or cfg.float_window_px <= 0 or len(uv) == 0:
        return out
    half = np.minimum(np.ceil(r_px).astype(np.int64), cfg.max_window_half_px) + cfg.roi_window_px
    z_near = surface_depth_many(dc, uv, half + cfg.float_window_px, frame_idx=frm, quantile=0.1)
    with np.errstate(invalid="ignore"):
        far = np.isfinite(z_near) & (z_mm - z_near > cfg.split_float_gap_mm)
    if far.any():
        out[far] = size_test(r_px[far], z_near[far], np.ones(int(far.sum()), bool), fx_px, cfg)[0]
    return out


def _area_split_pieces(big: np.ndarray, uv: np.ndarray, frm: np.ndarray, ratio: np.ndarray, table: np.ndarray,
                       blob_of_row: list, cfg) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Step 3d: the pieces of the candidates ``big`` (indices into ``uv`` (N, 2) crop px, ``frm``,
    ``ratio``) split by :func:`split_kmeans`, 2 or 3 by ``ratio``. Only candidates that are one
    contour's own (found unchanged in the contour rows ``table``, i.e. not merged by the kernel
    filter) are split. Returns (source candidate (P,), centres (P, 2) crop px, pixel counts (P,))
    or None when none was split."""
    src, cen, cnt = [], [], []
    for i in big.tolist():
        row = np.flatnonzero((table[:, 4] == frm[i]) & (table[:, 0] == uv[i, 0]) & (table[:, 1] == uv[i, 1]))
        if len(row) != 1 or blob_of_row[int(row[0])] is None:
            continue
        x, y, w, h, c = blob_of_row[int(row[0])]
        mask = np.zeros((h, w), np.uint8)
        cv2.drawContours(mask, [c], -1, 1, -1, offset=(-x, -y))
        n_mark = 3 if 0 < cfg.split_area_ratio3 <= ratio[i] else 2
        got = split_kmeans(mask, n_mark)
        if got is None:
            continue
        src += [i] * n_mark
        cen.append(got[0] + np.array([x, y], np.float64))
        cnt.append(got[1].astype(np.float64))
    if not src:
        return None
    return np.asarray(src, np.int64), np.concatenate(cen), np.concatenate(cnt)


def at_least(img: np.ndarray, level: float) -> np.ndarray:
    """The binary image (uint8, nonzero = True) of ``img >= level``, for findContours and moments.

    uint16 images (the Frames' IR) by ``cv2.compare`` against ceil(level), the same pixels as
    numpy's comparison (integers: x >= level iff x >= ceil(level)) at less cost; others by numpy."""
    if img.dtype == np.uint16 and np.isfinite(level) and level <= 65535:
        return cv2.compare(img, float(np.ceil(level)), cv2.CMP_GE)  # type: ignore[call-overload]  # stub: a scalar src2 is valid
    return np.ascontiguousarray(img >= level).view(np.uint8)


def detect_chunk(ir: np.ndarray, depth_mm: np.ndarray, cfg: KernelCluster.Config, k: Intrinsics,
                 roi: dict | None, crop: tuple[int, int, int, int]) -> tuple[list[list], np.ndarray]:
    """All four parts on a chunk of frames (F, H, W): per frame [(u, v, r_px, score, n_points)], and T (F,).

    Per-frame OpenCV work (thresholds, contours, fits) is looped; the numpy work (depth windows,
    ROI tests, circle histograms) is batched over the chunk.
    """
    u0, v0, u1, v1 = crop
    irc = ir[:, v0:v1, u0:u1]
    dc = depth_mm[:, v0:v1, u0:u1]
    n = ir.shape[0]
    full = ir.shape[1:]
    # (4c, version 1.4) the surface behind each static reflector, for markers passing in front of one
    refl_bg, refl_margin = None, cfg.reflector_depth_margin_mm
    if roi is not None and refl_margin > 0 and len(static_reflectors_px(roi)):
        # computed once, and only for a chunk with a candidate in front of a reflector
        refl_bg = lru_cache(maxsize=1)(lambda: reflector_background_mm(dc, roi, (u0, v0), cfg.roi_window_px,
                                                                      cfg.max_window_half_px))
    refl: dict[str, Any] = {"reflector_bg_mm": refl_bg, "reflector_margin_mm": refl_margin, "reflector_centre_px": cfg.reflector_centre_px}
    # (1) seeds and the adaptive threshold T (the chunk's seed images in one comparison)
    seeds_f: list[int] = []
    seeds_b: list[Sequence[int]] = []
    for t in range(n):
        cs, _ = cv2.findContours(at_least(irc[t], cfg.seed_threshold_counts), cv2.RETR_EXTERNAL,
                                 cv2.CHAIN_APPROX_SIMPLE)
        seeds_b.extend(map(cv2.boundingRect, cs))
        seeds_f.extend([t] * len(cs))
    thr = np.full(n, np.nan)
    if seeds_b:
        boxes = np.asarray(seeds_b)
        fi = np.asarray(seeds_f)
        cen_vu = np.stack([boxes[:, 1] + boxes[:, 3] // 2, boxes[:, 0] + boxes[:, 2] // 2], axis=1)
        half = np.minimum(np.maximum(boxes[:, 2], boxes[:, 3]) // 2, cfg.max_window_half_px) + cfg.roi_window_px
        _, inside = roi_filter(dc, cen_vu[:, ::-1].astype(np.float64), half, roi, k, (u0, v0),
                               cfg.pixel_offset_px, full, fi, **refl)
        kappa = circle_significant_values(irc, cen_vu[inside], cfg.circle_count, cfg.histogram_bins, fi[inside])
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
    # rows (u, v, area, n_points, frame, split) in box pixels of the crop
    rows: list[tuple[float, float, float, int, int, bool]] = []
    # (3d, version 1.4) per row its blob (x, y, w, h, contour) for the area split (None: a split half)
    blob_of_row: list[tuple | None] = []
    area_split = cfg.split_area_ratio > 0
    max_area, ell_min = cfg.max_area_px, max(cfg.ellipse_min_points, 5)
    split_on, refine = cfg.split_elongation > 0, cfg.centroid_refine == "intensity"
    border_fit, (bh, bw) = cfg.border_centre == "circle", irc.shape[1:]
    fit_ellipse, min_rect, bounding, contour_area = cv2.fitEllipse, cv2.minAreaRect, cv2.boundingRect, cv2.contourArea
    for t in range(n):
        binary = at_least(irc[t], thr[t])
        contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, approx)
        # FitEllipse perturbs degenerate contours (a 1-px line) with OpenCV's global RNG: seeded per
        # frame, a frame's candidates do not depend on what ran before (version 1.2)
        cv2.setRNGSeed(cfg.rng_seed)
        for c in contours:
            x, y, w, h = bounding(c)
            if w * h > max_area:
                continue
            m = len(c)
            # Eq. 1 (eq1_centroid) inlined for the fits; OpenCV converts the int32 points to float exactly
            elongated = False
            if m >= ell_min:
                (cu, cv), axes, _ = fit_ellipse(c)
                got = (float(cu), float(cv))
                # the fitted ellipse pre-selects elongated blobs (cheap); the pixel moments decide
                elongated = split_on and max(axes) >= 1.45 * max(min(axes), 1e-6)
            elif m >= 3:
                (cu, cv), _, _ = min_rect(c)
                got = (float(cu), float(cv))
            else:
                eq1 = eq1_centroid(c, dc[t], ellipse_min_points=cfg.ellipse_min_points,
                                   single_point_fitdepth=cfg.single_point_fitdepth)
                if eq1 is None:
                    continue
                got = eq1
            # pixel count by Pick's theorem (interior + boundary / 2 + 1), exact for CHAIN_APPROX_NONE
            area_px = float(contour_area(c)) + m / 2.0 + 1.0
            at_edge = border_fit and (x == 0 or y == 0 or x + w == bw or y + h == bh)
            if at_edge:
                # (3c) a disc cut by the border: its centre from the free arc, not the visible part's
                fit = border_circle_centre(c, (x, y, w, h), (bh, bw), cfg.border_fit_min_points)
                if fit is not None:
                    rows.append((fit[0], fit[1], area_px, m, t, False))
                    if area_split:
                        blob_of_row.append((x, y, w, h, c))
                    continue
            two = split_touching(binary[y:y + h, x:x + w], cfg.split_elongation) if elongated else None
            if two is not None:  # two touching markers: two candidates the kernel filter keeps apart
                for q in two:
                    rows.append((float(q[0] + x), float(q[1] + y), area_px / 2, m, t, True))
                if area_split:
                    blob_of_row += [None, None]
                continue
            if refine:
                got = intensity_centroid(irc[t], grow((x, y, x + w, y + h), 1, binary.shape), thr[t] / 2)
            rows.append((got[0], got[1], area_px, m, t, False))
            if area_split:
                blob_of_row.append((x, y, w, h, c))
    out: list[list] = [[] for _ in range(n)]
    if not rows:
        return out, thr
    table = np.array(rows, np.float64)  # the point counts and frames are small integers: exact
    uv = table[:, :2].copy()
    area = table[:, 2].copy()
    n_points = table[:, 3].astype(np.int64)
    frm_a = table[:, 4].astype(np.int64)
    split_a = table[:, 5].astype(bool)
    # (4) kernel cluster filter, per frame (the halves of a split blob are not merged again)
    if cfg.kernel_radius_px > 0:
        uv, area, n_points, frm_a, split_a = kernel_cluster_filter(uv, area, n_points, frm_a, split_a,
                                                                   cfg.kernel_radius_px)
    r_eq = np.sqrt(area / np.pi)

    def surface(uv_c: np.ndarray, r_c: np.ndarray, frm_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return candidate_surface(dc, uv_c, r_c, frm_c, roi, k, (u0, v0), cfg, full, refl)

    z_mm, inside = surface(uv, r_eq, frm_a)
    has_z = np.isfinite(z_mm)
    ratio, score, keep = size_test(r_eq, z_mm, inside, k.fx, cfg)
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
        if cfg.split_undo_retest:
            # the ROI and depth tests of the re-merged candidate at its own position: the first half
            # alone can lie outside the ROI (a disc cut by the image border, half of it at u < 1)
            z_mm[a_i], inside[a_i] = surface(uv[a_i], r_eq[a_i], frm_a[a_i])
            has_z[a_i] = np.isfinite(z_mm[a_i])
        _, score[a_i], keep[a_i] = size_test(r_eq[a_i], z_mm[a_i], inside[a_i], k.fx, cfg)
        keep[b_i] = False
    if area_split:
        # (3d) a blob too large for one marker at its depth is two (or three) merged markers
        with np.errstate(invalid="ignore"):
            big = np.flatnonzero(~split_a & has_z & (ratio >= cfg.split_area_ratio) & (ratio <= cfg.max_radius_ratio))
        if len(big):
            ratio_s = ratio.copy()
            ratio_s[big] = split_ratio(dc, uv[big], r_eq[big], z_mm[big], ratio[big], frm_a[big], k.fx, cfg)
            big = big[ratio_s[big] >= cfg.split_area_ratio]
        if len(big):
            pieces = _area_split_pieces(big, uv, frm_a, ratio_s, table, blob_of_row, cfg)
            if pieces is not None:
                src, p_uv, p_area = pieces
                p_frm, p_pts = frm_a[src], n_points[src]
                p_r = np.sqrt(p_area / np.pi)
                p_z, p_in = surface(p_uv, p_r, p_frm)
                _, p_score, p_keep = size_test(p_r, p_z, p_in, k.fx, cfg)
                # the merged candidate gives way to its pieces when at least one of them is a marker
                keep[np.unique(src[p_keep])] = False
                uv, r_eq, score = np.concatenate([uv, p_uv]), np.concatenate([r_eq, p_r]), np.concatenate([score, p_score])
                n_points, frm_a = np.concatenate([n_points, p_pts]), np.concatenate([frm_a, p_frm])
                keep = np.concatenate([keep, p_keep])
    sel = np.flatnonzero(keep)  # converted column by column (tolist: the same Python floats and ints)
    for f, *blob in zip(frm_a[sel].tolist(), (uv[sel, 0] + u0).tolist(), (uv[sel, 1] + v0).tolist(),
                        r_eq[sel].tolist(), score[sel].tolist(), n_points[sel].tolist(), strict=True):
        out[f].append(tuple(blob))
    return out, thr


def candidate_surface(dc: np.ndarray, uv: np.ndarray, r_px: np.ndarray, frm: np.ndarray, roi: dict | None,
                      k: Intrinsics, origin: tuple[int, int], cfg: KernelCluster.Config, full: tuple[int, int],
                      refl: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Surface depth (mm, NaN = none) and ROI test of candidates at ``uv`` (px, crop frame) of
    equivalent radius ``r_px``: the depth window grown by ``roi_window_px`` (4), and (4b) for a
    marker with only background around it (on a wand, at the silhouette) the nearest surface of a
    wider window, the limb it is fixed to."""
    half = np.minimum(np.ceil(r_px).astype(np.int64), cfg.max_window_half_px) + cfg.roi_window_px
    z_mm, inside = roi_filter(dc, uv, half, roi, k, origin, cfg.pixel_offset_px, full, frm, **refl)
    if roi is not None and cfg.float_window_px > 0 and not inside.all():
        z_mm, inside = float_marker_surface(dc, uv, half, z_mm, inside, roi, k, origin, cfg, full, frm, refl)
    return z_mm, inside


def size_test(r_px: np.ndarray, z_mm: np.ndarray, inside: np.ndarray, fx_px: float,
              cfg: KernelCluster.Config) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ratio, score, keep) of candidates of equivalent radius ``r_px`` at surface depth ``z_mm``:
    ratio = (r_eq + 0.5) / (r_exp + 0.5) against a marker's radius at that depth (+0.5 px: pixel
    quantisation of tiny discs), score exp(-|ln ratio|) (0.5 without a depth), kept when inside the
    ROI with the ratio within [min_radius_ratio, max_radius_ratio] (without a depth: unless
    ``require_depth``)."""
    has_z = np.isfinite(z_mm)
    with np.errstate(invalid="ignore", divide="ignore"):
        r_exp = fx_px * cfg.marker_diameter_m / 2 / (z_mm / 1000.0)
        ratio = (r_px + 0.5) / (r_exp + 0.5)
        size_ok = (ratio >= cfg.min_radius_ratio) & (ratio <= cfg.max_radius_ratio)
        score = np.where(has_z, np.exp(-np.abs(np.log(ratio))), 0.5)
    keep = np.where(has_z, inside & size_ok, not cfg.require_depth)
    return ratio, score, keep


class KernelCluster(DetectStage):
    """The method's marker detector: adaptive-threshold blob filter, contours, Eq. 1 fits, kernel cluster filter."""

    name = "kernel-cluster"
    # 1.4: merged markers split by blob area at their depth (3d: 2- / 3-means of the pixels) and
    # markers in front of a static reflector kept (4c: surface nearer than the reflector's);
    # 1.5: a floating candidate's area split judged at its limb's depth (split_float_gap_mm)
    version = "1.5"

    class Config(StageConfig):
        max_blobs: int = Field(24, ge=1, description="blob slots per frame (padded with NaN)")
        seed_threshold_counts: int = Field(30000, ge=1, le=65535, description="IR level of the seeds of the adaptive threshold, counts")
        circle_count: int = Field(5, ge=2, description="R_marker: concentric circles C(R_n), n = 1..R around a seed, px")
        histogram_bins: int = Field(16, ge=1, description="bins of the circles' histogram filter over 0..65535")
        edge_ratio: float = Field(2.0, ge=1, description="kappa_i / kappa_(i+1) ratio marking the marker edge")
        kappa_mean: Literal["all", "inner"] = Field("all", description="kappa_m = mean over all circles or n <= i_m")
        fallback_threshold_counts: int = Field(32768, ge=1, le=65535, description="T when no seed has an edge, counts")
        min_threshold_counts: int = Field(8000, ge=0, le=65535, description="lower bound of T, counts")
        contour_approx: Literal["none", "simple"] = Field("none", description="findContours chain approximation")
        ellipse_min_points: int = Field(6, ge=5, description="contour points needed for FitEllipse (paper: > 5)")
        single_point_fitdepth: int = Field(0, ge=0, le=1, description="FitDepth value accepting a 1-point contour (paper: 0)")
        centroid_refine: Literal["none", "intensity"] = Field(
            "none", description="optional sub-pixel refinement of the Eq. 1 centroid by IR weighting")
        kernel_radius_px: float = Field(2.5, ge=0, description="kernel cluster filter: candidates closer are merged, px")
        split_elongation: float = Field(
            1.7, description="a blob whose pixel moments are this elongated (sqrt of the eigenvalue ratio) is two "
                             "touching markers and is split in two; 0 = never split")
        split_min_radius_ratio: float = Field(
            0.75, ge=0, description="each half of a split blob needs this blob/expected radius ratio, else the split "
                              "is undone (a partly covered marker)")
        max_area_px: int = Field(1500, ge=1, description="largest blob area kept, pixels (px^2)")
        marker_diameter_m: float = Field(0.025, gt=0, description="marker diameter (radius check against depth), m")
        min_radius_ratio: float = Field(0.45, ge=0, description="smallest blob/expected radius ratio kept")
        max_radius_ratio: float = Field(2.2, gt=0, description="largest blob/expected radius ratio kept")
        roi_window_px: int = Field(4, ge=0, description="window growth for the surface depth of a blob, px")
        max_window_half_px: int = Field(8, ge=0, description="largest half size of a blob's depth window, px")
        require_depth: bool = Field(True, description="reject blobs without valid depth around them")
        float_window_px: int = Field(
            8, ge=0, description="version 1.1: a candidate whose surface lies outside the walkway ROI is retried with its "
                           "depth window this much wider (a wand marker off the limb's silhouette), px; 0 = "
                           "version 1.0 (rejected)")
        pixel_offset_px: float = Field(0.5, ge=-1, le=1, description="pixel-centre offset of the projection (libfreenect2: 0.5), px")
        rng_seed: int = Field(
            0, ge=-2**31, le=2**31 - 1, description="version 1.2: OpenCV's RNG is seeded with this before each frame's fits (FitEllipse "
                           "perturbs degenerate contours randomly; before 1.2 the result depended on earlier calls)")
        border_centre: Literal["circle", "centroid"] = Field(
            "circle", description="version 1.3: centre of a blob touching the border of the processed image (the "
                                  "image or the walkway crop): 'circle' = a circle fitted to its contour points off "
                                  "the border, when well conditioned (else the Eq. 1 centroid); 'centroid' = the "
                                  "Eq. 1 centroid of the visible part (version 1.2)")
        split_undo_retest: bool = Field(
            True, description="version 1.3: a split undone (halves too small) is tested against the ROI and depth at "
                              "its merged position; False = with the first half's tests (version 1.2)")
        border_fit_min_points: int = Field(
            6, ge=3, description="version 1.3: fewest contour points off the border for the border circle fit")
        split_area_ratio: float = Field(
            1.42, ge=0, description="version 1.4: a candidate that is one contour's own (not split, not merged by the "
                                    "kernel filter) whose radius ratio (r_eq + 0.5) / (r_exp + 0.5) at its depth is at "
                                    "least this is two merged markers (a heel passing the other foot's toe) and is "
                                    "split by 2-means of its pixels; each piece is then tested like any candidate "
                                    "(development cohort: single markers up to 1.36, two merged 1.45-1.56); 0 = off "
                                    "(version 1.3)")
        split_area_ratio3: float = Field(
            1.72, ge=0, description="version 1.4: radius ratio from which a blob split by area is three markers "
                                    "(3-means; development cohort: 1.81-1.85 for ankle, heel and the other toe); "
                                    "0 = at most two")
        split_float_gap_mm: float = Field(
            300.0, ge=0, description="version 1.5: a candidate whose window's surface lies more than this behind the "
                                     "nearest surface of the window float_window_px wider (a wand marker seen against "
                                     "the background) is judged for the area split at that nearer surface, its limb, "
                                     "mm; 0 = at its window's surface (version 1.4)")
        reflector_depth_margin_mm: float = Field(
            150.0, ge=0, description="version 1.4: a candidate on a static reflector's pixels is not the reflector "
                                     "(and is tested like any candidate) when the median depth of its window is "
                                     "nearer than the reflector's own surface (the farthest over the chunk's frames) "
                                     "by more than this: a marker passing in front of the hidden reflector, mm; 0 = "
                                     "every candidate on a reflector is rejected (version 1.3)")
        reflector_centre_px: float = Field(
            1.5, ge=0, description="version 1.4: a candidate closer than this to a static reflector's centre is the "
                                   "reflector whatever its depth (a reflector seen past a leg that covers most of "
                                   "its depth window), px")

        @field_validator("split_area_ratio", "split_area_ratio3")
        @classmethod
        def _area_ratio_off_or_above_one(cls, v: float) -> float:
            # a single marker's ratio is about 1.2: a value <= 1 would split every marker
            if v != 0 and v <= 1:
                raise ValueError("must be 0 (off) or above 1 (a single marker's radius ratio is about 1.2)")
            return v

        @field_validator("split_elongation")
        @classmethod
        def _split_off_or_elongated(cls, v: float) -> float:
            # a blob's moment elongation is >= 1 (a disc): a value in (0, 1) would split every blob the
            # ellipse pre-selects, as 1 does (a fraction mistaken for the ratio); < 0 would be off silently
            if v != 0 and v < 1:
                raise ValueError("must be 0 (never split) or at least 1 (a round disc's elongation)")
            return v

        @model_validator(mode="after")
        def _radius_range(self) -> KernelCluster.Config:
            if self.min_radius_ratio >= self.max_radius_ratio:
                raise ValueError(f"min_radius_ratio ({self.min_radius_ratio}) must be below max_radius_ratio "
                                 f"({self.max_radius_ratio})")
            if self.split_area_ratio > 0 and 0 < self.split_area_ratio3 <= self.split_area_ratio:
                raise ValueError(f"split_area_ratio3 ({self.split_area_ratio3}) must be above split_area_ratio "
                                 f"({self.split_area_ratio}) or 0")
            return self

    def run(self, ctx: StageContext, **inputs: Any) -> dict[str, Artifact]:
        frames: Frames = inputs["frames"]
        scene: Scene | None = inputs.get("scene")
        return {"blobs": run_detector(frames, scene, ctx, self.config, detect_chunk)}


def run_detector(frames: Frames, scene: Scene | None, ctx: StageContext, cfg, chunk_fn,
                 block_frames: int = 32) -> Blobs:
    """Run a chunk detector over the frames in blocks of ``block_frames`` (shared by the detect plugins).

    ``chunk_fn(ir (F, H, W), depth_mm (F, H, W), cfg, intrinsics, roi_params | None, crop)`` returns
    per-frame blob lists and the per-frame thresholds.
    """
    k = ctx.trial.intrinsics
    roi = scene_roi_params(scene)
    n = frames.ir.shape[0]
    h, w = frames.ir.shape[1:]
    crop = roi_image_box(roi, k, (h, w), cfg.pixel_offset_px) if roi is not None else (0, 0, w, h)
    per: list[list] = []
    thr = np.zeros(n, np.float32)
    unit = ctx.trial.depth_unit_mm
    for a in range(0, n, block_frames):
        b = min(n, a + block_frames)
        ir = np.asarray(frames.ir[a:b])
        d = np.asarray(frames.depth[a:b])
        if unit != 1.0:
            d = np.clip(np.rint(d.astype(np.float64) * unit), 0, 65535).astype(np.uint16)
        blobs, thr[a:b] = chunk_fn(ir, d, cfg, k, roi, crop)
        per.extend(blobs)
    return pack_blobs(per, thr, cfg.max_blobs)
