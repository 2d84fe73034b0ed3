"""Marker depth restoration: a retro-reflector's own depth pixels are 0, so take the surface around it.

Three estimators, all vectorised over many blobs of a block of frames:

* ``histogram`` (paper, Section II-C): grow the marker region by delta = 3, cluster the valid
  depths around it (a 1-D histogram clustering: sorted depths split where consecutive values are
  more than ``gap_mm`` apart, i.e. empty histogram bins of that width), weight each cluster by
  the mean closeness of its pixels to the centroid (1 - r / r_max, "significant mean relative
  distance"), keep clusters holding at least ``min_weight_frac`` of the weight, and choose by the
  marker-dependent rule:

  - ``near`` (knee, ankle, heel, toe; shoulder when topmost): T0 = Min(D), the nearest significant
    cluster;
  - ``far_window`` (hip, femur, which the swinging arm may cover): T1 = Max(D1), the far edge of
    the farthest significant cluster still on the body (within ``body_span_mm`` of the nearest),
    T0 = T1 - W; the depth is the weighted mean of the pixels in [T0, T1].

* ``ring-median``: the median of the valid ring (no clustering).
* ``sphere-centre`` is applied on top of a surface depth by :func:`along_ray`: the surface point
  is pushed along the viewing ray by the marker radius (towards the camera for a marker sitting
  on the surface seen behind it).

The trial drivers of the identify stage (step 2 of :mod:`kinegait.stages.identify.subject_model`):
:func:`restore_depths` gives every candidate of a (T, H, W) depth stack its near-rule, far-window,
ring-median, dominant-cluster and nearest-surface depths, reading the stack block by block;
:func:`wide_nearest_depth` the nearest surface of a wider window (step 2b, floating markers);
:func:`floor_mask` the scene's floor plane, whose pixels the windows leave out
(:class:`FloorPlane`; subject-model version 1.4). Depths in mm, pixels (u, v) = (column, row),
the floor plane and the rays in the camera frame (m; rays as X/Z, Y/Z).
"""

from __future__ import annotations

import itertools
import math
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from kinegait.stages.common.camera import ray_table

if TYPE_CHECKING:
    from kinegait.artifacts import Scene
    from kinegait.trial import Intrinsics

__all__ = ["FloorPlane", "along_ray", "floor_mask", "floor_slope", "gather_windows", "histogram_depths",
           "nearest_surface", "restore_depths", "ring_median_depth", "sorted_valid", "sorted_windows", "take_pixels",
           "wide_nearest_depth", "window_order"]


def take_pixels(stack: np.ndarray, fi: np.ndarray | None, vv: np.ndarray, uu: np.ndarray) -> np.ndarray:
    """``stack[fi, vv, uu]`` (or ``stack[vv, uu]`` for one image with ``fi`` None) for in-range,
    broadcastable integer indices, by one flat ``np.take`` on the array's memory: the same values
    as numpy's multi-index fancy indexing at a third of its cost (windows of many blobs).
    ``stack`` may be a strided view (a crop); its memory is addressed through its strides."""
    a = np.asarray(stack)
    it = a.itemsize
    if a.size and a.flags.c_contiguous:
        flat = a.reshape(-1)
        steps = [math.prod(a.shape[i + 1:]) for i in range(a.ndim)]
    elif a.size == 0 or any(st < 0 or st % it for st in a.strides):  # unusual layouts: plain indexing
        return a[vv, uu] if fi is None else a[fi, vv, uu]
    else:
        steps = [st // it for st in a.strides]
        span = sum((n - 1) * st for n, st in zip(a.shape, steps, strict=True)) + 1
        flat = np.lib.stride_tricks.as_strided(a, shape=(span,), strides=(it,), writeable=False)
    idx = vv * steps[-2] + uu * steps[-1]
    if fi is not None:
        idx = idx + np.asarray(fi, np.int64) * steps[0]
    return np.take(flat, idx)


def square_windows(stack: np.ndarray, fi: np.ndarray | None, cv: np.ndarray, cu: np.ndarray, hm: int) -> np.ndarray:
    """The (2 hm + 1)-pixel square windows (N, S, S) centred on rows ``cv`` and columns ``cu``
    (integers) of ``stack[fi]`` (F, H, W), or of one image (H, W) with ``fi`` None; pixels
    beyond the image repeat its edge (as :func:`take_pixels` with clipped indices gives them).

    Windows inside the image are copied as blocks from a sliding-window view (~10 x faster than
    gathering their pixels one by one); only those at the border go through :func:`take_pixels`.
    """
    a = np.asarray(stack)
    n, s = len(cv), 2 * hm + 1
    h, w = a.shape[-2:]
    cv, cu = np.asarray(cv, np.int64), np.asarray(cu, np.int64)
    off = np.arange(-hm, hm + 1)

    def clipped(j: np.ndarray) -> np.ndarray:
        vv = np.clip(cv[j, None, None] + off[None, :, None], 0, h - 1)
        uu = np.clip(cu[j, None, None] + off[None, None, :], 0, w - 1)
        return take_pixels(a, None if fi is None else np.asarray(fi, np.int64)[j, None, None], vv, uu)

    if n == 0 or hm < 0 or s > h or s > w:
        return clipped(np.arange(n))
    edge = (cv < hm) | (cv >= h - hm) | (cu < hm) | (cu >= w - hm)
    view = np.lib.stride_tricks.sliding_window_view(a, (s, s), axis=(-2, -1))
    r0, c0 = np.clip(cv - hm, 0, h - s), np.clip(cu - hm, 0, w - s)
    out = view[r0, c0] if fi is None else view[np.asarray(fi, np.int64), r0, c0]
    if edge.any():
        j = np.flatnonzero(edge)
        out[j] = clipped(j)
    return out


def gather_windows(depth: np.ndarray, frame_idx: np.ndarray, uv: np.ndarray, half_px: np.ndarray,
                   lo_mm: float = 500.0, hi_mm: float = 4500.0,
                   floor: tuple[np.ndarray, float, float, int] | None = None,
                   window_half_px: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Square windows around N blobs of a depth stack (F, H, W) mm.

    A row holds the (2 h + 1)^2 pixels of the square of half size h = ``window_half_px`` (default:
    the largest ``half_px``; pass it to gather parts of one set of blobs separately, e.g. frame
    chunk by frame chunk, into rows of one length); pixels beyond a blob's own ``half_px`` are invalid.

    ``floor`` = (slope (H, W), offset_m, margin_m, min_keep) drops the floor's pixels: a pixel of
    depth Z (m) lies ``Z * slope + offset_m`` above the floor plane (slope: the floor normal . the
    pixel's undistorted ray, :func:`floor_slope`), and pixels less than ``margin_m`` above it are
    invalid, unless fewer than ``min_keep`` valid pixels off the floor would remain in the window.
    Returns (values (N, S) float64 mm with NaN for invalid / outside, relative distance to the
    centroid r / r_max (N, S), valid mask (N, S)).
    """
    n = len(uv)
    if n == 0:
        return np.zeros((0, 1)), np.zeros((0, 1)), np.zeros((0, 1), bool)
    half = np.asarray(half_px, np.int64)
    hm = int(half.max()) if window_half_px is None else int(window_half_px)
    off = np.arange(-hm, hm + 1)
    h, w = depth.shape[-2:]
    cu = np.rint(uv[:, 0]).astype(np.int64)
    cv = np.rint(uv[:, 1]).astype(np.int64)
    vv = cv[:, None, None] + off[None, :, None]
    uu = cu[:, None, None] + off[None, None, :]
    # in the image and in the blob's own window: rows (N, S, 1) and columns (N, 1, S) apart, one broadcast
    row_ok = (vv >= 0) & (vv < h) & (np.abs(off)[None, :, None] <= half[:, None, None])
    col_ok = (uu >= 0) & (uu < w) & (np.abs(off)[None, None, :] <= half[:, None, None])
    ok = row_ok & col_ok
    vals = square_windows(depth, frame_idx, cv, cu, hm).astype(np.float64)
    ok &= (vals > lo_mm) & (vals <= hi_mm)
    if floor is not None:
        slope, offset_m, margin_m, min_keep = floor
        height = vals * 1e-3 * square_windows(slope, None, cv, cu, hm) + offset_m
        off_floor = ok & (height >= margin_m)
        # a window with (almost) nothing but floor keeps it: the floor is then the marker's surface
        keep = off_floor.reshape(n, -1).sum(axis=1) >= min_keep
        ok = np.where(keep[:, None, None], off_floor, ok)
    du = uu - uv[:, 0, None, None]
    dv = vv - uv[:, 1, None, None]
    r = np.hypot(du, dv)
    rmax = np.maximum(half[:, None, None] * np.sqrt(2.0), 1.0)
    rel = r / rmax
    vals = np.where(ok, vals, np.nan)
    return vals.reshape(n, -1), rel.reshape(n, -1), ok.reshape(n, -1)


def floor_slope(normal: np.ndarray, rays_x: np.ndarray, rays_y: np.ndarray) -> np.ndarray:
    """Per pixel, the floor normal (camera frame, pointing up) dotted with the pixel's undistorted
    ray (X/Z, Y/Z, 1): a pixel of depth Z lies ``Z * slope + d`` above the plane n.p + d = 0."""
    n = np.asarray(normal, np.float64)
    return n[0] * rays_x + n[1] * rays_y + n[2]


def window_order(vals: np.ndarray) -> np.ndarray:
    """Per row, the argsort of the window depths (N, S) mm with invalid (NaN) pixels last as +inf."""
    return np.argsort(np.where(np.isfinite(vals), vals, np.inf), axis=1)


def sorted_windows(vals: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """:func:`window_order` and :func:`sorted_valid` of the window depths (N, S) mm at once (one
    masking of the invalid pixels for both): (order, (sorted depths, valid count))."""
    fin = np.isfinite(vals)
    v = np.where(fin, vals, np.inf)
    order = np.argsort(v, axis=1)
    return order, (np.take(v, _flat_order(order)), fin.sum(axis=1))


def _flat_order(order: np.ndarray) -> np.ndarray:
    """Flat indices (N, S) into a C-ordered (N, S) array of a per-row ``order``: ``np.take(x,
    _flat_order(order))`` is ``np.take_along_axis(x, order, axis=1)`` at less cost."""
    return order + (np.arange(order.shape[0]) * order.shape[1])[:, None]


def sorted_valid(vals: np.ndarray, order: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Window depths (N, S) mm sorted per row with invalid (NaN) pixels last as +inf, and the
    valid count per row: computed once, shared by the sort-based depth estimates (``order``:
    :func:`window_order` of ``vals``, when known: the same values without a second sort)."""
    fin = np.isfinite(vals)
    v = np.where(fin, vals, np.inf)
    srt = np.sort(v, axis=1) if order is None else np.take(v, _flat_order(order))
    return srt, fin.sum(axis=1)


def ring_median_depth(vals: np.ndarray, presorted: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Median of the valid window depths per blob, mm (NaN when none); ``presorted`` =
    :func:`sorted_valid` of ``vals`` when the caller has it already."""
    if vals.size == 0:
        return np.full(len(vals), np.nan)
    # sort-based (np.nanmedian is slow on many short rows); mean of the two middle values
    srt, cnt = sorted_valid(vals) if presorted is None else presorted
    rows = np.arange(len(vals))
    lo = srt[rows, np.clip((cnt - 1) // 2, 0, vals.shape[1] - 1)]
    hi = srt[rows, np.clip(cnt // 2, 0, vals.shape[1] - 1)]
    return np.where(cnt > 0, 0.5 * (lo + hi), np.nan)


def histogram_depths(vals: np.ndarray, rel: np.ndarray, *, gap_mm: float = 30.0, min_weight_frac: float = 0.15,
                     body_span_mm: float = 150.0, window_mm: float = 80.0, near_quantile: float | None = None,
                     order: np.ndarray | None = None, sorted_vals: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Histogram-clustering depths per blob, mm (NaN without valid depth).

    The near rule gives the cluster's closeness-weighted mean, or with ``near_quantile`` that
    quantile of its depths (the near edge); likewise the far-window rule for its window. Returns (near rule, far-window rule, dominant
    cluster): the dominant cluster is the one of
    largest closeness weight, i.e. the surface the marker most likely sits on, used when the
    marker's label is not known yet. ``order``: :func:`window_order` of ``vals`` when the caller
    has it already (the sort is most of the cost); ``sorted_vals``: the depths in that order with
    invalid pixels as +inf (:func:`sorted_valid`'s first array), when known.
    """
    n, s = vals.shape
    near = np.full(n, np.nan)
    far = np.full(n, np.nan)
    dom = np.full(n, np.nan)
    if n == 0 or s == 0:
        return near, far, dom
    ok = np.isfinite(vals)
    if order is None:
        order = window_order(vals)
    flat = _flat_order(order)
    sv = np.take(np.where(ok, vals, np.inf), flat) if sorted_vals is None else sorted_vals
    sw = np.take(np.where(ok, 1.0 - np.clip(rel, 0, 1) + 1e-3, 0.0), flat)
    sok = np.isfinite(sv)
    jump = np.zeros_like(sok)
    with np.errstate(invalid="ignore"):  # inf - inf past the valid pixels
        jump[:, 1:] = (sv[:, 1:] - sv[:, :-1]) > gap_mm
    cid = np.cumsum(jump, axis=1)  # cluster id per sorted pixel, ascending depth
    key = (np.arange(n)[:, None] * s + cid)[sok]
    wts = sw[sok]
    dep = sv[sok]
    nk = n * s
    wsum = np.bincount(key, wts, minlength=nk).reshape(n, s)
    dsum = np.bincount(key, wts * dep, minlength=nk).reshape(n, s)
    # a cluster's far edge: its last depth (the depths are sorted, the keys ascend; np.maximum.at
    # gives the same at many times the cost)
    last = np.ones(len(key), bool)
    last[:-1] = key[1:] != key[:-1]
    dmax = np.full(nk, -np.inf)
    dmax[key[last]] = dep[last]
    dmax = dmax.reshape(n, s)
    total = wsum.sum(axis=1, keepdims=True)
    sig = (wsum >= min_weight_frac * total) & (wsum > 0)
    has = sig.any(axis=1)
    if not has.any():
        return near, far, dom
    first = np.argmax(sig, axis=1)  # nearest significant cluster
    rows = np.arange(n)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = dsum / wsum
    if near_quantile is None:
        near = np.where(has, mean[rows, first], np.nan)
    else:
        # the near edge of the cluster: on a convex limb the marker's base is the surface point
        # nearest the camera, the surrounding pixels curve away from it
        cnt = np.bincount(key, minlength=nk).reshape(n, s)
        start = np.concatenate([np.zeros((n, 1), np.int64), np.cumsum(cnt, axis=1)[:, :-1]], axis=1)
        pos_q = start[rows, first] + np.floor(near_quantile * np.maximum(cnt[rows, first] - 1, 0)).astype(np.int64)
        near = np.where(has, sv[rows, np.clip(pos_q, 0, s - 1)], np.nan)
    dom = np.where(has, mean[rows, np.argmax(wsum, axis=1)], np.nan)
    # far window: the farthest significant cluster within body_span of the nearest one
    within = sig & (mean <= near[:, None] + body_span_mm)
    last = s - 1 - np.argmax(within[:, ::-1], axis=1)
    t1 = dmax[rows, last]
    t0 = t1 - window_mm
    inwin = sok & (sv >= t0[:, None]) & (sv <= t1[:, None])
    wwin = np.where(inwin, sw, 0.0)
    if near_quantile is None:
        with np.errstate(invalid="ignore", divide="ignore"):
            far = np.where(has, (wwin * np.where(inwin, sv, 0.0)).sum(axis=1) / wwin.sum(axis=1), np.nan)
    else:  # the same quantile of the window's depths (sorted, so the window is a contiguous run)
        n_in = inwin.sum(axis=1)
        first_in = np.argmax(inwin, axis=1)
        q_idx = first_in + np.floor(near_quantile * np.maximum(n_in - 1, 0)).astype(np.int64)
        far = np.where(has & (n_in > 0), sv[rows, np.clip(q_idx, 0, s - 1)], np.nan)
    return near, far, dom


def along_ray(points_m: np.ndarray, offset_m: float) -> np.ndarray:
    """Move camera points (..., 3) along their viewing rays by ``offset_m`` (positive = away from the camera)."""
    p = np.asarray(points_m, np.float64)
    norm = np.linalg.norm(p, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return p * (norm + offset_m) / norm


def nearest_surface(vals: np.ndarray, quantile: float,
                    presorted: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Per row, the ``quantile`` of the finite values (N, S) (sort-based; NaN where none);
    ``presorted`` = :func:`sorted_valid` of ``vals`` when the caller has it already."""
    if vals.size == 0:
        return np.zeros(len(vals))
    srt, cnt = sorted_valid(vals) if presorted is None else presorted
    idx = np.clip(np.floor(quantile * np.maximum(cnt - 1, 0)).astype(np.int64), 0, vals.shape[1] - 1)
    return np.where(cnt > 0, srt[np.arange(len(vals)), idx], np.nan)


def restore_depths(depth, cen: np.ndarray, rad: np.ndarray, ok: np.ndarray, unit_mm: float, *, max_half_px: int,
                   grow_px: int, gap_mm: float, min_weight_frac: float, body_span_mm: float, window_mm: float,
                   near_quantile: float | None, block: int = 64, floor: FloorPlane | None = None
                   ) -> dict[str, np.ndarray]:
    """Near-rule, far-window, ring-median, dominant-cluster and nearest-surface (10th percentile) depths
    (T, B) mm of the candidates ``ok`` (centroids ``cen`` (T, B, 2) px, radii ``rad`` (T, B) px) in
    the depth stack ``depth`` (T, H, W; ``unit_mm`` mm per stored unit), reading it block by block
    (only the rows and columns the blobs span). The window of a candidate is its radius capped at
    ``max_half_px``, grown by ``grow_px`` (delta); ``gap_mm`` ... ``near_quantile`` are
    :func:`histogram_depths`' parameters. ``floor`` (:func:`floor_mask`): the floor's pixels are
    left out of the windows (:func:`gather_windows`)."""
    t_n, b_n = ok.shape
    out = {k: np.full((t_n, b_n), np.nan) for k in ("near", "far", "ring", "dominant", "nearest")}
    for a in range(0, t_n, block):
        b = min(t_n, a + block)
        sel = ok[a:b]
        if not sel.any():
            continue
        fi, bi = np.nonzero(sel)
        uv = cen[a:b][fi, bi].astype(np.float64)
        r = np.nan_to_num(rad[a:b][fi, bi], nan=1.0)
        half = np.minimum(np.ceil(r).astype(np.int64), max_half_px) + grow_px
        # read only the rows/columns spanned by the blobs of this block
        hm = int(half.max())
        u0 = max(int(np.floor(uv[:, 0].min())) - hm - 1, 0)
        v0 = max(int(np.floor(uv[:, 1].min())) - hm - 1, 0)
        u1 = int(np.ceil(uv[:, 0].max())) + hm + 2
        v1 = int(np.ceil(uv[:, 1].max())) + hm + 2
        vals, rel = _block_windows(depth, a, b, (v0, v1, u0, u1), fi, uv, half, hm, unit_mm,
                                   _crop_floor(floor, v0, v1, u0, u1))
        # one sort for the clustering and the sort-based estimates
        order, srt = sorted_windows(vals)
        near, far, dom = histogram_depths(vals, rel, gap_mm=gap_mm, min_weight_frac=min_weight_frac,
                                          body_span_mm=body_span_mm, window_mm=window_mm, near_quantile=near_quantile,
                                          order=order, sorted_vals=srt[0])
        out["near"][a + fi, bi] = near
        out["far"][a + fi, bi] = far
        out["dominant"][a + fi, bi] = dom
        out["ring"][a + fi, bi] = ring_median_depth(vals, srt)
        out["nearest"][a + fi, bi] = nearest_surface(vals, 0.1, srt)
    return out


def _block_windows(depth, a: int, b: int, crop: tuple[int, int, int, int], fi: np.ndarray, uv: np.ndarray,
                   half: np.ndarray, hm: int, unit_mm: float, floor: tuple | None) -> tuple[np.ndarray, np.ndarray]:
    """gather_windows' (values, relative distances) of the blobs of frames ``a:b`` (``fi`` relative
    to ``a``, ``uv`` in image pixels) in the crop (v0, v1, u0, u1) of the depth stack, as of one
    crop of the block's frames, gathered stored chunk by stored chunk: a crop across the store's
    frame chunks (:meth:`kinegait.framereader.FrameStack.chunk_bounds`) is a copy (~20 MB for 64
    frames), a crop within one is a view of the decoded chunk."""
    v0, v1, u0, u1 = crop
    edges = depth.chunk_bounds(a, b) if hasattr(depth, "chunk_bounds") else [a, b]
    rel_uv = uv - np.array([u0, v0])
    vals = rel = None
    for f0, f1 in itertools.pairwise(edges):
        j = np.flatnonzero((fi >= f0 - a) & (fi < f1 - a))
        if len(j) == 0:
            continue
        d = np.asarray(depth[f0:f1, v0:v1, u0:u1])
        if unit_mm != 1.0:
            d = d.astype(np.float64) * unit_mm
        v, r, _ = gather_windows(d, fi[j] - (f0 - a), rel_uv[j], half[j], floor=floor, window_half_px=hm)
        if vals is None or rel is None:
            vals, rel = np.empty((len(fi), v.shape[1])), np.empty((len(fi), r.shape[1]))
        vals[j], rel[j] = v, r
    assert vals is not None and rel is not None  # the block has blobs (the caller skips empty blocks)
    return vals, rel


class FloorPlane(NamedTuple):
    """The floor for step 2's windows: the plane (unit normal, camera frame, pointing up; offset d
    in n.p + d = 0, m), the camera's per-pixel rays (H, W, 2) and the margin rule. The per-pixel
    slope (:func:`~kinegait.stages.common.depth_restore.floor_slope`) is computed for the crops
    the windows read only (the whole image's slope cost ~1.7 ms a trial)."""

    normal: np.ndarray
    rays: np.ndarray
    offset_m: float
    margin_m: float
    min_keep: int


def floor_mask(scene: Scene | None, shape: tuple[int, int], intrinsics: Intrinsics, margin_m: float,
               min_keep: int, offset_px: float) -> FloorPlane | None:
    """The floor for step 2's windows (version 1.4), or None without a floor plane or with
    ``margin_m`` 0; :func:`_crop_floor` gives a crop's (slope (h, w), offset_m, margin_m,
    min_keep) for :func:`gather_windows`. ``shape`` (H, W) of the depth images; the rays of the
    camera ``intrinsics`` with the pixel-centre offset ``offset_px``; a window keeps the floor
    where fewer than ``min_keep`` valid pixels off it would remain.

    Seen from a camera above the floor, the floor just below a foot marker in the image lies
    nearer the camera than the foot, so the near rule (T0 = Min(D) for ankle, heel and toe) took
    the floor's depth for a toe marker ~2 cm above it (30-60 mm too near on simulated walks).
    The walkway ROI keeps the floor (its lower bound is below the floor, for the feet), so the
    restoration drops the pixels less than ``margin_m`` above the floor plane itself.
    """
    if scene is None or margin_m <= 0:
        return None
    rays = ray_table(intrinsics, shape[1], shape[0], offset_px)  # cached per camera
    return FloorPlane(np.asarray(scene.floor_normal), rays, float(scene.floor_offset_m), margin_m, min_keep)


def _crop_floor(floor: FloorPlane | None, v0: int, v1: int, u0: int, u1: int
                ) -> tuple[np.ndarray, float, float, int] | None:
    """gather_windows' floor for the image crop [v0:v1, u0:u1]: the slope of its pixels (the same
    values as the whole image's slope cropped)."""
    if floor is None:
        return None
    rays = floor.rays[v0:v1, u0:u1]
    return floor_slope(floor.normal, rays[..., 0], rays[..., 1]), floor.offset_m, floor.margin_m, floor.min_keep


def wide_nearest_depth(depth, cen: np.ndarray, rad: np.ndarray, sel: np.ndarray, unit_mm: float, *,
                       max_half_px: int, grow_px: int, widen_px: int, floor: FloorPlane | None = None) -> np.ndarray:
    """Step 2b: nearest surface (10th percentile, mm; NaN elsewhere) of the candidates ``sel`` (T, B) in
    depth windows ``widen_px`` wider than :func:`restore_depths`' window (radius capped at
    ``max_half_px``, grown by ``grow_px``; frames read one by one: few candidates need it)."""
    out = np.full(sel.shape, np.nan)
    for t in np.flatnonzero(sel.any(axis=1)):
        bi = np.flatnonzero(sel[t])
        uv = cen[t, bi].astype(np.float64)
        r = np.nan_to_num(rad[t, bi], nan=1.0)
        half = np.minimum(np.ceil(r).astype(np.int64), max_half_px) + grow_px + widen_px
        hm = int(half.max())
        u0 = max(int(np.floor(uv[:, 0].min())) - hm - 1, 0)
        v0 = max(int(np.floor(uv[:, 1].min())) - hm - 1, 0)
        v1, u1 = int(np.ceil(uv[:, 1].max())) + hm + 2, int(np.ceil(uv[:, 0].max())) + hm + 2
        d = np.asarray(depth[t:t + 1, v0:v1, u0:u1])
        if unit_mm != 1.0:
            d = d.astype(np.float64) * unit_mm
        vals, _, _ = gather_windows(d, np.zeros(len(bi), np.int64), uv - np.array([u0, v0]), half,
                                    floor=_crop_floor(floor, v0, v1, u0, u1))
        out[t, bi] = nearest_surface(vals, 0.1)
    return out
