"""Helpers shared by the marker detectors: grown windows, FitDepth (Eq. 2-3), ROI tests, packing.

Pixel frame: (u, v) = (column, row); windows are half-open integer boxes ``(u0, v0, u1, v1)``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from kinegait.stages.common.camera import camera_to_pixel, pixel_to_camera, ray_table
from kinegait.stages.common.depth_restore import square_windows
from kinegait.stages.common.walkway import roi_contains
from pydantic import Field

from kinegait.artifacts import Blobs, Scene
from kinegait.stage import StageConfig
from kinegait.trial import Intrinsics

__all__ = [
    "blob_surface_depth_mm",
    "border_circle_centre",
    "fit_depth",
    "grow",
    "pack_blobs",
    "roi_image_box",
    "on_static_reflector",
    "reflector_background_mm",
    "static_reflector_hits",
    "static_reflectors_px",
    "scene_roi_params",
    "surface_depth_many",
]


class BaselineDetectorConfig(StageConfig):
    """Parameters shared by the baseline detectors (blob slots, walkway ROI test, projection)."""

    max_blobs: int = Field(24, ge=1, description="blob slots per frame (padded with NaN)")
    use_roi: bool = Field(True, description="reject blobs outside the scene's walkway ROI")
    window_px: int = Field(4, ge=0, description="window growth for the surface depth of a blob, px")
    pixel_offset_px: float = Field(0.5, ge=-1, le=1, description="pixel-centre offset of the projection (libfreenect2: 0.5), px")


def grow(box: tuple[int, int, int, int], delta: int, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """Eq. 2, Grow: the bounding box (u0, v0, u1, v1) expanded by ``delta`` px, clipped to the image."""
    u0, v0, u1, v1 = box
    h, w = shape
    return max(u0 - delta, 0), max(v0 - delta, 0), min(u1 + delta, w), min(v1 + delta, h)


def fit_depth(depth_mm: np.ndarray, box: tuple[int, int, int, int], lo_mm: float = 500.0, hi_mm: float = 4500.0,
              tau: int = 0) -> int:
    """Eq. 3, FitDepth: 1 when more than ``tau`` pixels of the window have depth in (lo, hi] mm, else 0."""
    u0, v0, u1, v1 = box
    win = depth_mm[v0:v1, u0:u1]
    return int(np.count_nonzero((win > lo_mm) & (win <= hi_mm)) > tau)


def blob_surface_depth_mm(depth_mm: np.ndarray, box: tuple[int, int, int, int], lo_mm: float = 500.0,
                          hi_mm: float = 4500.0) -> float:
    """Nearest-surface depth around a blob: the 25th percentile of valid depth in the window, mm (NaN if none).

    The lower quartile rather than the median: a marker near a silhouette edge has background
    pixels in its window, and the marker lies on the nearer surface.
    """
    u0, v0, u1, v1 = box
    win = depth_mm[v0:v1, u0:u1]
    vals = win[(win > lo_mm) & (win <= hi_mm)]
    if vals.size == 0:
        return float("nan")
    return float(np.percentile(vals, 25))


def surface_depth_many(depth_mm: np.ndarray, centres_uv: np.ndarray, half_px: np.ndarray | int,
                       lo_mm: float = 500.0, hi_mm: float = 4500.0, quantile: float = 0.25,
                       frame_idx: np.ndarray | None = None) -> np.ndarray:
    """Vectorised :func:`blob_surface_depth_mm` for N centres (N, 2) px in square windows of half size ``half_px``.

    ``depth_mm`` is one image (H, W) or a stack (F, H, W) with ``frame_idx`` (N,) naming each
    centre's frame. The centres are grouped by half size; each group's windows are sampled on one
    grid and sorted together, so a whole chunk costs a handful of numpy calls (and one large
    blob does not widen every window). The value is the ``floor(quantile * (count - 1))``-th
    smallest valid depth of the window. Returns mm, NaN where no valid depth.
    """
    c = np.rint(np.asarray(centres_uv, np.float64)).astype(np.int64).reshape(-1, 2)
    n = len(c)
    if n == 0:
        return np.zeros(0)
    half = np.broadcast_to(np.asarray(half_px, np.int64), (n,))
    fi = None
    if depth_mm.ndim == 3:
        fi = np.zeros(n, np.int64) if frame_idx is None else np.asarray(frame_idx, np.int64)
    out = np.full(n, np.nan)
    for hm in np.unique(half):
        sel = np.flatnonzero(half == hm)
        out[sel] = _surface_depth_square(depth_mm, c[sel], int(hm), lo_mm, hi_mm, quantile,
                                         None if fi is None else fi[sel])
    return out


def _surface_depth_square(depth_mm: np.ndarray, c: np.ndarray, hm: int, lo_mm: float, hi_mm: float,
                          quantile: float, fi: np.ndarray | None) -> np.ndarray:
    """:func:`surface_depth_many` for centres (N, 2) px of one half size ``hm`` (windows clipped to the image)."""
    n = len(c)
    off = np.arange(-max(hm, 0), max(hm, 0) + 1)
    h, w = depth_mm.shape[-2:]
    vv = c[:, 1, None, None] + off[None, :, None]
    uu = c[:, 0, None, None] + off[None, None, :]
    inside = (vv >= 0) & (vv < h) & (uu >= 0) & (uu < w)
    if hm < 0:
        inside &= False
    vals = square_windows(depth_mm, fi, c[:, 1], c[:, 0], max(hm, 0))
    small_int = np.issubdtype(vals.dtype, np.integer) and vals.dtype.itemsize <= 2
    if not small_int:
        vals = vals.astype(np.float64)
    ok = inside & (vals > lo_mm) & (vals <= hi_mm)
    if small_int:
        # integer depth (uint16 mm): sorted as int32 with an out-of-range sentinel, cheaper than float64
        srt = np.where(ok, vals.astype(np.int32), np.int32(1 << 30)).reshape(n, -1)
    else:
        srt = np.where(ok, vals, np.inf).reshape(n, -1)
    srt.sort(axis=1)
    cnt = ok.reshape(n, -1).sum(axis=1)
    idx = np.clip(np.floor(quantile * (cnt - 1)).astype(np.int64), 0, srt.shape[1] - 1)
    got = srt[np.arange(n), idx].astype(np.float64)
    return np.where(cnt > 0, got, np.nan)


def border_circle_centre(contour: np.ndarray, box: tuple[int, int, int, int], shape: tuple[int, int],
                         min_points: int = 6, max_radius_factor: float = 2.0) -> tuple[float, float, float] | None:
    """Centre (u, v) and radius (px) of a marker disc clipped at the image border, from its free arc; None if unfit.

    ``contour`` (N, 1, 2) is the outer contour of a blob with bounding box ``box`` = (x, y, w, h)
    in an image of ``shape`` (H, W). The contour points on the border rows / columns are the cut,
    not the marker's edge, so an algebraic circle (Kasa) is fitted to the others only: they are
    the centres of the disc's boundary pixels, symmetric about the disc centre. The fit is kept
    only when well conditioned: at least ``min_points`` free points not on one line, a radius
    + 0.5 px between 0.8 and ``max_radius_factor`` times half the blob's largest extent (its
    chord along the border is at most the diameter), and a centre moved from the contour's
    point mean towards the border it touches, by at most 1.5 radii. None when the blob does
    not touch the border.
    """
    x, y, w, h = box
    hh, ww = shape
    pts = contour.reshape(-1, 2).astype(np.float64)
    on_border = (pts[:, 0] <= 0) | (pts[:, 1] <= 0) | (pts[:, 0] >= ww - 1) | (pts[:, 1] >= hh - 1)
    if not on_border.any():
        return None
    free = np.unique(pts[~on_border], axis=0)
    if len(free) < min_points:
        return None
    # outward direction of the border(s) the blob touches (a corner blob touches two)
    out = np.array([float(x + w >= ww) - float(x <= 0), float(y + h >= hh) - float(y <= 0)])
    mean = free.mean(axis=0)
    q = free - mean  # centred: the 3 x 3 system is then well scaled
    a = np.column_stack([q, np.ones(len(q))])
    b = -(q * q).sum(axis=1)
    sol, _, rank, sv = np.linalg.lstsq(a, b, rcond=None)
    if rank < 3 or sv[-1] < 1e-3 * sv[0]:  # free points (nearly) on one line: no circle
        return None
    c = -0.5 * sol[:2]
    r2 = float(c @ c - sol[2])
    if r2 <= 0:
        return None
    r = float(np.sqrt(r2))
    half_extent = 0.5 * max(w, h)
    if not (0.8 * half_extent <= r + 0.5 <= max_radius_factor * half_extent):
        return None
    if float(c @ out) < -0.5 or float(np.hypot(*c)) > 1.5 * r + 0.5:  # must move towards the cut, about a radius
        return None
    return float(c[0] + mean[0]), float(c[1] + mean[1]), r


def blob_points_fast(uv: np.ndarray, z_m: np.ndarray, k: Intrinsics, pixel_offset_px: float,
                     shape: tuple[int, int]) -> np.ndarray:
    """Camera points (N, 3) m of blobs from the per-pixel ray table (nearest pixel; for ROI tests)."""
    table = ray_table(k, shape[1], shape[0], pixel_offset_px)
    iu = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, shape[1] - 1)
    iv = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, shape[0] - 1)
    r = table[iv, iu]
    z = np.asarray(z_m, np.float64)
    return np.stack([r[:, 0] * z, r[:, 1] * z, z], axis=1)


def static_reflectors_px(params: dict[str, Any] | None) -> np.ndarray:
    """The clean stage's static reflectors as rows (u, v, radius_px) (R, 3); (0, 3) when none."""
    return np.asarray((params or {}).get("static_reflectors_px", []), np.float64).reshape(-1, 3)


def static_reflector_hits(params: dict[str, Any] | None, uv: np.ndarray, margin_px: float = 2.0) -> np.ndarray:
    """(N, R) bool: blob n (uv (N, 2) px, full image) lies within radius + ``margin_px`` of static reflector r."""
    refl = static_reflectors_px(params)
    if len(refl) == 0 or len(uv) == 0:
        return np.zeros((len(uv), len(refl)), bool)
    d = np.linalg.norm(np.asarray(uv, np.float64)[:, None, :] - refl[None, :, :2], axis=-1)
    return d <= refl[None, :, 2] + margin_px


def on_static_reflector(params: dict[str, Any] | None, uv: np.ndarray, margin_px: float = 2.0) -> np.ndarray:
    """True for blobs (N, 2) px lying on a static reflector listed by the clean stage (u, v, radius_px)."""
    return np.asarray(static_reflector_hits(params, uv, margin_px).any(axis=1))


def reflector_background_mm(depth_mm: np.ndarray, params: dict[str, Any] | None, offset_uv: tuple[int, int],
                            window_px: int, max_half_px: int, quantile: float = 0.1) -> np.ndarray:
    """Surface depth (mm) behind each static reflector (R,): per frame of the stack ``depth_mm``
    (F, H, W; image crop at ``offset_uv``) the ``quantile`` of the valid depth in a window of half
    size min(ceil(radius), ``max_half_px``) + ``window_px`` around the reflector (as for a blob),
    the farthest over the frames. A walking subject passes in front of a reflector for a few
    frames only, so the farthest is the reflector's own surface; NaN where no frame has depth.
    """
    refl = static_reflectors_px(params)
    if len(refl) == 0:
        return np.zeros(0)
    f = depth_mm.shape[0]
    uv = np.tile(refl[:, :2] - np.asarray(offset_uv, np.float64), (f, 1))
    half = np.tile(np.minimum(np.ceil(refl[:, 2]).astype(np.int64), max_half_px) + window_px, f)
    z = surface_depth_many(depth_mm, uv, half, quantile=quantile,
                           frame_idx=np.repeat(np.arange(f), len(refl))).reshape(f, len(refl))
    ok = np.isfinite(z)
    return np.where(ok.any(axis=0), np.where(ok, z, -np.inf).max(axis=0), np.nan)


def scene_roi_params(scene: Scene | None) -> dict[str, Any] | None:
    """The walkway model of a Scene (None when the Scene has none, e.g. another clean plugin)."""
    if scene is None or "walk_axis" not in scene.params:
        return None
    return scene.params


def roi_image_box(params: dict[str, Any], k: Intrinsics, shape: tuple[int, int], pixel_offset_px: float,
                  margin_px: int = 8) -> tuple[int, int, int, int]:
    """Image bounding box (u0, v0, u1, v1) of the walkway prism (its 8 corners, plus points along edges)."""
    c = np.asarray(params["centroid_m"])
    a, b, n = (np.asarray(params[x]) for x in ("walk_axis", "lateral_axis", "normal"))
    pts = []
    for s in np.linspace(params["s_min_m"], params["s_max_m"], 5):
        for w in (params["w_min_m"], params["w_max_m"]):
            for h in (params["h_min_m"], params["h_max_m"]):
                # point with floor coordinates (s, w, h): c + s a + w b + h n (c lies on the floor)
                pts.append(c + s * a + w * b + h * n)
    p = np.array(pts)
    p[:, 2] = np.clip(p[:, 2], max(params["z_min_m"], 0.05), params["z_max_m"])
    uv = camera_to_pixel(p, k, pixel_offset_px)
    h_img, w_img = shape
    uv = uv[np.isfinite(uv).all(axis=1)]
    if len(uv) == 0:
        return 0, 0, w_img, h_img
    u0 = int(np.clip(np.floor(uv[:, 0].min()) - margin_px, 0, w_img))
    u1 = int(np.clip(np.ceil(uv[:, 0].max()) + margin_px + 1, 0, w_img))
    v0 = int(np.clip(np.floor(uv[:, 1].min()) - margin_px, 0, h_img))
    v1 = int(np.clip(np.ceil(uv[:, 1].max()) + margin_px + 1, 0, h_img))
    return u0, v0, u1, v1


def blob_in_roi(params: dict[str, Any] | None, uv: np.ndarray, z_m: np.ndarray, k: Intrinsics,
                pixel_offset_px: float) -> np.ndarray:
    """True for blobs (uv (N, 2) px, surface depth z (N,) m) inside the walkway ROI; all True without a model."""
    if params is None:
        return np.ones(len(uv), bool)
    p = pixel_to_camera(uv[:, 0], uv[:, 1], z_m, k, pixel_offset_px)
    return roi_contains(params, p)


def pack_blobs(per_frame: list[list[tuple[float, float, float, float, int]]], thresholds: np.ndarray,
               max_blobs: int) -> Blobs:
    """Blobs artifact from per-frame lists of (u, v, radius_px, score, n_contours), best scores kept."""
    n = len(per_frame)
    cen = np.full((n, max_blobs, 2), np.nan, np.float32)
    rad = np.full((n, max_blobs), np.nan, np.float32)
    score = np.zeros((n, max_blobs), np.float32)
    ncont = np.zeros((n, max_blobs), np.int16)
    kept: list[tuple[float, float, float, float, int]] = []
    frame_of: list[int] = []
    slot: list[int] = []
    for t, lst in enumerate(per_frame):
        if len(lst) > max_blobs:
            lst = sorted(lst, key=lambda b: -b[3])[:max_blobs]
        kept.extend(lst)
        frame_of.extend([t] * len(lst))
        slot.extend(range(len(lst)))
    if kept:  # one assignment per field (the same casts as element by element)
        vals = np.array([b[:4] for b in kept], np.float64)
        cen[frame_of, slot] = vals[:, :2]
        rad[frame_of, slot] = vals[:, 2]
        score[frame_of, slot] = vals[:, 3]
        ncont[frame_of, slot] = np.array([b[4] for b in kept], np.int64)
    return Blobs(centroid_px=cen, radius_px=rad, score=score, n_contours=ncont,
                 threshold=np.asarray(thresholds, np.float32).reshape(n))
