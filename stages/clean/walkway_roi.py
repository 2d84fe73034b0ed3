"""Clean stage of the method: the trapezoidal cylindrical walkway ROI (paper, Section II-A)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

import numpy as np
from kinegait.stages.common.camera import border_rays, depth_to_points, ray_table
from kinegait.stages.common.walkway import ransac_plane, scene_params, to_floor_coords, view_wedge_half_angle_deg
from pydantic import Field, model_validator

from kinegait.artifacts import Artifact, Frames, Scene
from kinegait.framereader import read_frames_at
from kinegait.stage import CleanStage, StageConfig, StageContext

__all__ = ["WalkwayRoi", "estimate_floor_square", "lane_width_from_motion", "static_reflectors"]


def _nanmedian_frames(d: np.ndarray) -> np.ndarray:
    """Per-pixel median over frames (axis 0) ignoring NaN; NaN where a pixel has no valid frame.

    ``np.nanmedian``'s values (the mean of the two middle values for an even count) from one
    sort, without its masked-array path (~5x slower for a few frames).
    """
    d = np.asarray(d, np.float64)
    if d.shape[0] == 0:
        return np.full(d.shape[1:], np.nan)
    srt = np.sort(d, axis=0)  # NaN last
    cnt = np.count_nonzero(~np.isnan(d), axis=0)
    lo, hi = np.maximum((cnt - 1) // 2, 0), cnt // 2
    a = np.take_along_axis(srt, lo[None], 0)[0]
    b = np.take_along_axis(srt, np.minimum(hi, d.shape[0] - 1)[None], 0)[0]
    return np.where(cnt > 0, np.where(lo == hi, a, (a + b) / 2), np.nan)


def estimate_floor_square(depth_frames: np.ndarray, points_fn: Callable[[np.ndarray], np.ndarray], *,
                          ransac_threshold_m: float = 0.02, motion_threshold_m: float = 0.15, stride_px: int = 4,
                          beta_deg: float = 70.0, lane_margin_m: float = 0.3, seed: int = 0,
                          grid_fn: GridFn | None = None) -> tuple[np.ndarray, dict]:
    """Floor square corners (4, 3) m estimated from a few depth frames (F, H, W) in mm.

    1. RANSAC plane among the lower-half depth points of the per-pixel median frame (the floor);
    2. the walking lane: points that move (|depth - median| > ``motion_threshold_m``) above the
       floor give the lane's lateral extent (5th-95th percentiles, plus ``lane_margin_m``;
       without motion, the visible floor's); along the walk the square spans the view wedge of
       angle ``beta_deg`` centred on the sensor's foot point.

    ``points_fn(depth_mm) -> (..., H, W, 3)`` is the depth-to-camera projection; ``grid_fn``
    (optional, see :func:`grid_projection`) the same for the pixels of a grid only. Only the
    pixels of the ``stride_px`` grid are used, so only they are computed (median, projection).
    Returns the corners and diagnostics (inlier count, moving points).
    """
    d = np.asarray(depth_frames)
    if d.ndim != 3 or d.shape[0] == 0:
        raise ValueError(f"floor estimation needs at least one depth frame, got shape {d.shape}")
    h_img, s = d.shape[1], stride_px
    rows = np.arange(0, h_img, s)
    lower_rows = np.arange(h_img // 2, h_img, s)
    need = np.union1d(rows, lower_rows)  # the grid rows and the lower half's (the same when h/2 is on the grid)
    dg = d[:, need, ::s].astype(np.float64)
    dg[dg == 0] = np.nan
    med = _nanmedian_frames(dg)
    # the projection of the full median image, sampled on the grid: the ray table's grid pixels
    grid_fn = grid_fn or _grid_via_image(points_fn, (d.shape[1], d.shape[2]))
    pts = grid_fn(np.nan_to_num(med, nan=0.0), need, s)
    pos = {int(r): k for k, r in enumerate(need)}
    lower = pts[[pos[int(r)] for r in lower_rows]].reshape(-1, 3)
    n, off, _ = ransac_plane(lower, threshold_m=ransac_threshold_m, seed=seed)
    grid = [pos[int(r)] for r in rows]
    allp = pts[grid].reshape(-1, 3)
    finite = np.isfinite(allp).all(axis=1)
    floor_pts = allp[finite & (np.abs(allp @ n + off) < ransac_threshold_m)]
    # provisional frame: origin at the floor points' centroid
    c0 = floor_pts.mean(axis=0)
    ex = np.array([1.0, 0.0, 0.0])
    a = ex - (ex @ n) * n
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    if b @ c0 < 0:
        b = -b
    dgrid, mgrid = dg[:, grid], med[grid]
    with np.errstate(invalid="ignore"):
        mv = np.abs(dgrid - mgrid) > motion_threshold_m * 1000.0
    moving = []
    for f in np.flatnonzero(mv.any(axis=(1, 2))):
        # the grid samples projected as an image of the grid's size (as since version 1.0; this
        # only selects the moving points whose lateral spread sets the lane, mostly from Z)
        p = points_fn(np.where(mv[f], d[f, ::s, ::s], 0).astype(np.float64))
        p = p[np.isfinite(p).all(axis=-1)]
        moving.append(p[(p @ n + off) > 0.05])
    mov = np.concatenate(moving) if moving else np.zeros((0, 3))
    src = mov if len(mov) >= 30 else floor_pts
    w0, w1 = np.percentile((src - c0) @ b, [5, 95])
    w0, w1 = w0 - lane_margin_m, w1 + lane_margin_m
    # along the walk: symmetric about the sensor's foot point over the view wedge (the start and
    # end points of the beta model), not the motion extent, which depends on where the subject was
    cam_s, cam_w = float(a @ -c0), float(b @ -c0)
    half = (0.5 * (w0 + w1) - cam_w) * np.tan(np.radians(beta_deg) / 2)
    s0, s1 = cam_s - half, cam_s + half
    corners2 = [(s0, w0), (s1, w0), (s1, w1), (s0, w1)]
    corners = np.array([c0 + si * a + wi * b for si, wi in corners2])
    corners -= np.outer(corners @ n + off, n)  # exactly on the plane
    return corners, {"floor_inliers": len(floor_pts), "moving_points": len(mov),
                     "lane_from": "motion" if src is mov else "visible-floor"}


#: ``grid_fn(depth_mm_on_grid, rows, stride_px) -> (..., len(rows), W / stride, 3)`` m: the camera
#: points of the grid pixels (``rows``, every ``stride_px`` column) of a full-size depth image.
GridFn = Callable[[np.ndarray, np.ndarray, int], np.ndarray]


def grid_projection(k: Any, width: int, height: int, pixel_offset_px: float) -> GridFn:
    """``grid_fn`` of :func:`~kinegait.stages.common.camera.depth_to_points` (depth unit 1 mm).

    The same operations on the grid's rays only: the values are those of projecting the full
    image and sampling the grid, at a fraction of the cost.
    """
    def grid_fn(depth_mm: np.ndarray, rows: np.ndarray, stride_px: int) -> np.ndarray:
        table = ray_table(k, width, height, pixel_offset_px)[rows, ::stride_px]
        z = np.asarray(depth_mm).astype(np.float64) * (1.0 / 1000.0)
        z = np.where(z > 0.001, z, np.nan)
        return np.stack([table[..., 0] * z, table[..., 1] * z, z], axis=-1)

    return grid_fn


def _grid_via_image(points_fn: Callable[[np.ndarray], np.ndarray], shape: tuple[int, int]) -> GridFn:
    """``grid_fn`` from a full-image projection: the grid values in a full image, projected, sampled."""
    def grid_fn(depth_mm: np.ndarray, rows: np.ndarray, stride_px: int) -> np.ndarray:
        depth_mm = np.asarray(depth_mm)
        full = np.zeros((*depth_mm.shape[:-2], *shape))
        full[..., rows, ::stride_px] = depth_mm
        return points_fn(full)[..., rows, ::stride_px, :]

    return grid_fn


def static_reflectors(ir_frames: np.ndarray, threshold_counts: float, min_fraction: float = 0.5,
                      tol_px: float = 1.5) -> np.ndarray:
    """Reflective scene objects: saturated blobs at the same pixel in most sampled frames.

    ``ir_frames`` (K, H, W) frames sampled evenly over the trial. A blob counts as static when a
    blob lies within ``tol_px`` of it in at least ``min_fraction`` of the frames; a walking
    subject's markers move (a foot rests for one stance phase only). Returns (N, 3) rows of
    (u, v, radius_px).
    """
    import cv2

    k = ir_frames.shape[0]
    h, w = ir_frames.shape[1:3]
    # 16-bit labels when they cannot overflow (at most ceil(h/2) ceil(w/2) 8-connected components):
    # the same stats and centroids, ~3x faster in OpenCV 5 than 32-bit labels
    ltype = cv2.CV_16U if ((h + 1) // 2) * ((w + 1) // 2) < 65535 else cv2.CV_32S
    cents, radii, frame = [], [], []
    for f in range(k):
        mask = (np.asarray(ir_frames[f]) >= threshold_counts).astype(np.uint8)
        num, _lab, stats, cen = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=ltype)
        cents.append(cen[1:num])
        radii.append(np.sqrt(stats[1:num, cv2.CC_STAT_AREA] / np.pi))
        frame.append(np.full(num - 1, f))
    if k == 0 or not sum(len(c) for c in cents):
        return np.zeros((0, 3))
    cen_a = np.concatenate(cents)
    rad_a = np.concatenate(radii)
    fr_a = np.concatenate(frame)
    d = np.linalg.norm(cen_a[:, None] - cen_a[None], axis=-1)
    close = d <= tol_px
    # number of distinct frames with a blob close to each blob
    counts = (close.astype(np.int32) @ (fr_a[:, None] == np.arange(k)[None]).astype(np.int32) > 0).sum(axis=1)
    static = counts >= max(2, int(np.ceil(min_fraction * k)))
    out: list[list[float]] = []
    taken = np.zeros(len(cen_a), bool)
    for i in np.flatnonzero(static):
        if taken[i]:
            continue
        grp = close[i] & static
        taken |= grp
        out.append([*cen_a[grp].mean(axis=0).tolist(), float(rad_a[grp].max())])
    return np.asarray(out).reshape(-1, 3)


def lane_width_from_motion(depth_frames: np.ndarray, points_fn: Callable[[np.ndarray], np.ndarray], params: dict,
                           motion_threshold_m: float, stride_px: int = 4,
                           grid_fn: GridFn | None = None) -> tuple[float, float] | None:
    """Lateral (w) extent of the moving pixels above the floor (5th-95th percentiles), m; None without motion.

    Moving pixels of the ``stride_px`` grid: depth more than ``motion_threshold_m`` from the
    per-pixel median of the frames (F, H, W) mm; they are projected as pixels of the full image.
    """
    d = np.asarray(depth_frames, np.float64)[:, ::stride_px, ::stride_px]
    d[d == 0] = np.nan
    med = _nanmedian_frames(d)
    with np.errstate(invalid="ignore"):
        mv = np.abs(d - med) > motion_threshold_m * 1000.0
    frames = np.flatnonzero(mv.any(axis=(1, 2)))
    if frames.size == 0:
        return None
    grid_fn = grid_fn or _grid_via_image(points_fn, (depth_frames.shape[1], depth_frames.shape[2]))
    rows = np.arange(0, depth_frames.shape[1], stride_px)
    p = grid_fn(np.where(mv[frames], d[frames], 0.0), rows, stride_px)[mv[frames]]
    p = p[np.isfinite(p).all(axis=1)]
    fc = to_floor_coords(params, p)
    w = fc[fc[:, 2] > 0.05, 1]
    if w.size < 30:
        return None
    lo, hi = np.percentile(w, [5, 95])
    return float(lo), float(hi)


class WalkwayRoi(CleanStage):
    """Trapezoidal cylindrical walkway ROI from the floor square (given, or found by RANSAC).

    Paper, Section II-A: L = distance from the sensor to the floor square's centroid; walking
    start/end points at -/+ L tan(beta / 2) along the walking axis (view angle beta = 70 deg);
    valid region limited to the sensor's reliable depth range. The trapezoid's sides (the view
    wedge about the sensor's foot point) are the sensor's own view edges, from the trial's
    intrinsics (``wedge``; with beta / 2 the distortion-widened outer columns of a Kinect v2
    image, ~0.5-2 deg beyond 35, were cut off). Beyond the paper (both can be
    switched off): the ROI is narrowed laterally to the lane where the subject is seen moving,
    and reflective scene objects (saturated blobs static over the trial) are listed in
    ``params["static_reflectors_px"]`` as (u, v, radius_px) for the detectors to discard. The Scene's ``params`` hold the
    model (see :mod:`kinegait.stages.common.walkway`) that detect/identify use to discard blobs
    outside the ROI (background clutter, reflective distractors).
    """

    name = "walkway-roi"
    version = "1.1"  # 1.1: the trapezoid's sides are the sensor's view edges (wedge="sensor"), not beta / 2

    class Config(StageConfig):
        beta_deg: float = Field(70.0, gt=0, lt=180, description="view angle beta of the walkway model (the "
                                "walking start / end points at -/+ L tan(beta / 2)), deg")
        wedge: Literal["sensor", "beta"] = Field(
            "sensor", description="sides of the trapezoid: 'sensor' = the sensor's own view edges (the undistorted "
                                  "rays of the image's first and last columns, version 1.1), 'beta' = half-angle "
                                  "beta / 2 about the sensor's foot point (version 1.0: the image's outer few "
                                  "columns fell outside it, beta = 70 deg being the pinhole Kinect v2's angle)")
        lateral_margin_m: float = Field(0.0, ge=0, description="ROI margin beyond the floor square's lateral edges, m")
        lane_from_motion: bool = Field(True, description="narrow the ROI laterally to the walking lane seen moving")
        lane_margin_m: float = Field(0.3, ge=0, description="margin around the moving lane's lateral extent, m")
        static_reflectors: bool = Field(True, description="find reflective scene objects (static saturated blobs)")
        static_threshold_counts: int = Field(30000, ge=1, le=65535, description="IR level of the static-reflector search, counts")
        static_min_fraction: float = Field(0.5, ge=0, le=1, description="fraction of sampled frames a static reflector is seen in")
        height_min_m: float = Field(-0.05, description="lowest ROI height above the floor, m")
        height_max_m: float = Field(2.2, description="highest ROI height above the floor, m")
        z_min_m: float = Field(0.5, ge=0, description="reliable depth range: nearest Z, m")
        z_max_m: float = Field(4.5, gt=0, description="reliable depth range: farthest Z, m")
        auto_floor: bool = Field(True, description="estimate the floor square by RANSAC when the trial has no corners")
        auto_frames: int = Field(9, ge=1, description="frames sampled (evenly) for the floor, lane and reflector estimates")
        ransac_threshold_m: float = Field(0.025, gt=0, description="RANSAC inlier distance to the floor plane, m")
        motion_threshold_m: float = Field(0.15, gt=0, description="depth change marking moving (subject) pixels, m")
        pixel_offset_px: float = Field(0.5, ge=-1, le=1, description="pixel-centre offset of the projection (libfreenect2: 0.5), px")

        @model_validator(mode="after")
        def _ranges(self) -> WalkwayRoi.Config:
            # an empty height or depth range leaves no ROI: every blob would be rejected downstream
            if self.height_min_m >= self.height_max_m:
                raise ValueError(f"height_min_m ({self.height_min_m}) must be below height_max_m ({self.height_max_m})")
            if self.z_min_m >= self.z_max_m:
                raise ValueError(f"z_min_m ({self.z_min_m}) must be below z_max_m ({self.z_max_m})")
            return self

    config: Config  # what Stage.__init__ stores (typed StageConfig there)

    @classmethod
    def contract_inputs(cls, n_frames: int) -> dict[str, Frames] | None:
        """Realistic contract-test inputs: a short synthetic walk (no floor corners: RANSAC path)."""
        if n_frames == 0:
            return None
        from kinegait.stages.common.synthetic_markers import WalkerSpec, synth_trial

        tr = synth_trial(WalkerSpec(n_frames=n_frames, seed=3))
        return {"frames": Frames(ir=tr.ir, depth=tr.depth, timestamp_us=tr.timestamp_us)}

    def run(self, ctx: StageContext, **inputs: Any) -> dict[str, Artifact]:
        frames: Frames = inputs["frames"]
        cfg = self.config
        k = ctx.trial.intrinsics
        given = ctx.trial.scene.floor_corners_camera_m
        diag: dict = {}
        n = frames.depth.shape[0]
        idx = np.unique(np.linspace(0, n - 1, min(cfg.auto_frames, n)).round().astype(int)) if n else np.zeros(0, int)
        # a few frames spread over the trial (lazy stores: only their Blosc blocks are read)
        depth = (read_frames_at(frames.depth, idx.tolist()) * ctx.trial.depth_unit_mm
                 if n else np.zeros((0, frames.depth.shape[1], frames.depth.shape[2])))

        def points_fn(dmm: np.ndarray) -> np.ndarray:
            return depth_to_points(dmm, k, 1.0, cfg.pixel_offset_px)

        grid_fn = grid_projection(k, frames.depth.shape[2], frames.depth.shape[1], cfg.pixel_offset_px)

        if given is not None:
            corners = np.asarray(given, np.float64)
            if corners.shape != (4, 3):
                raise ValueError(f"trial {ctx.trial.trial_id}: scene.floor_corners_camera_m must be 4 x 3 (m), "
                                 f"got shape {corners.shape}")
            source = "calibration"
        else:
            if not cfg.auto_floor:
                raise ValueError(f"trial {ctx.trial.trial_id}: no scene.floor_corners_camera_m and auto_floor is off")
            if n == 0:
                raise ValueError(f"trial {ctx.trial.trial_id}: no frames to estimate the floor from")
            corners, diag = estimate_floor_square(depth, points_fn, ransac_threshold_m=cfg.ransac_threshold_m,
                                                  motion_threshold_m=cfg.motion_threshold_m, beta_deg=cfg.beta_deg,
                                                  lane_margin_m=cfg.lane_margin_m, grid_fn=grid_fn)
            source = "ransac"
        params = scene_params(corners, beta_deg=cfg.beta_deg, lateral_margin_m=cfg.lateral_margin_m,
                              height_min_m=cfg.height_min_m, height_max_m=cfg.height_max_m,
                              z_min_m=cfg.z_min_m, z_max_m=cfg.z_max_m)
        if cfg.wedge == "sensor":
            h_img, w_img = frames.depth.shape[1:]
            params["wedge_half_angle_deg"] = view_wedge_half_angle_deg(
                params, border_rays(k, w_img, h_img, cfg.pixel_offset_px))
        params["corners_source"] = source
        if cfg.lane_from_motion and n >= 2:
            lane = lane_width_from_motion(depth, points_fn, params, cfg.motion_threshold_m, grid_fn=grid_fn)
            if lane is not None:
                params["w_min_m"] = max(params["w_min_m"], lane[0] - cfg.lane_margin_m)
                params["w_max_m"] = min(params["w_max_m"], lane[1] + cfg.lane_margin_m)
                params["lane_from_motion_m"] = [lane[0], lane[1]]
        reflectors = np.zeros((0, 3))
        if cfg.static_reflectors and n >= 4:
            ir = read_frames_at(frames.ir, idx.tolist())
            reflectors = static_reflectors(ir, cfg.static_threshold_counts, cfg.static_min_fraction)
        params["static_reflectors_px"] = reflectors.tolist()
        params["pixel_offset_px"] = cfg.pixel_offset_px
        params.update(diag)
        return {"scene": Scene(floor_corners_m=corners, floor_normal=params["normal"],
                               floor_offset_m=params["offset_m"], params=params)}

