"""Clean stage of the method: the trapezoidal cylindrical walkway ROI (paper, Section II-A)."""

from __future__ import annotations

import numpy as np
from kinegait.stages.common.camera import depth_to_points
from kinegait.stages.common.walkway import ransac_plane, scene_params
from pydantic import Field

from kinegait.artifacts import Frames, Scene
from kinegait.stage import CleanStage, StageConfig, StageContext

__all__ = ["WalkwayRoi", "estimate_floor_square"]


def estimate_floor_square(depth_frames: np.ndarray, points_fn, *, ransac_threshold_m: float = 0.02,
                          motion_threshold_m: float = 0.15, stride_px: int = 4, beta_deg: float = 70.0,
                          lane_margin_m: float = 0.3,
                          seed: int = 0) -> tuple[np.ndarray, dict]:
    """Floor square corners (4, 3) m estimated from a few depth frames (F, H, W) in mm.

    1. RANSAC plane among the lower-half depth points of the per-pixel median frame (the floor);
    2. the walking lane: points that move (|depth - median| > ``motion_threshold_m``) above the
       floor give the lane's lateral extent (5th-95th percentiles, plus ``lane_margin_m``;
       without motion, the visible floor's); along the walk the square spans the view wedge of angle ``beta_deg`` centred on
       the sensor's foot point.

    ``points_fn(depth_mm) -> (..., H, W, 3)`` is the depth-to-camera projection.
    Returns the corners and diagnostics (inlier count, moving points).
    """
    d = np.asarray(depth_frames)
    if d.ndim != 3 or d.shape[0] == 0:
        raise ValueError(f"floor estimation needs at least one depth frame, got shape {d.shape}")
    dd = d.astype(np.float64)
    dd[dd == 0] = np.nan
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(dd, axis=0)
    med_mm = np.nan_to_num(med, nan=0.0)
    pts = points_fn(med_mm)
    h_img = pts.shape[0]
    lower = pts[h_img // 2::stride_px, ::stride_px].reshape(-1, 3)
    n, off, _ = ransac_plane(lower, threshold_m=ransac_threshold_m, seed=seed)
    allp = pts[::stride_px, ::stride_px].reshape(-1, 3)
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
    cents, radii, frame = [], [], []
    for f in range(k):
        mask = (np.asarray(ir_frames[f]) >= threshold_counts).astype(np.uint8)
        num, _lab, stats, cen = cv2.connectedComponentsWithStats(mask, connectivity=8)
        for c in range(1, num):
            cents.append(cen[c])
            radii.append(np.sqrt(stats[c, cv2.CC_STAT_AREA] / np.pi))
            frame.append(f)
    if not cents or k == 0:
        return np.zeros((0, 3))
    cen_a = np.asarray(cents)
    rad_a = np.asarray(radii)
    fr_a = np.asarray(frame)
    d = np.linalg.norm(cen_a[:, None] - cen_a[None], axis=-1)
    close = d <= tol_px
    # number of distinct frames with a blob close to each blob
    counts = np.array([len(np.unique(fr_a[close[i]])) for i in range(len(cen_a))])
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


def lane_width_from_motion(depth_frames: np.ndarray, points_fn, params: dict, motion_threshold_m: float,
                           stride_px: int = 4) -> tuple[float, float] | None:
    """Lateral (w) extent of the moving pixels above the floor (5th-95th percentiles), m; None without motion."""
    import warnings

    from kinegait.stages.common.walkway import to_floor_coords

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


class WalkwayRoi(CleanStage):
    """Trapezoidal cylindrical walkway ROI from the floor square (given, or found by RANSAC).

    Paper, Section II-A: L = distance from the sensor to the floor square's centroid; walking
    start/end points at -/+ L tan(beta / 2) along the walking axis (view angle beta = 70 deg);
    valid region limited to the sensor's reliable depth range. Beyond the paper (both can be
    switched off): the ROI is narrowed laterally to the lane where the subject is seen moving,
    and reflective scene objects (saturated blobs static over the trial) are listed in
    ``params["static_reflectors_px"]`` as (u, v, radius_px) for the detectors to discard. The Scene's ``params`` hold the
    model (see :mod:`kinegait.stages.common.walkway`) that detect/identify use to discard blobs
    outside the ROI (background clutter, reflective distractors).
    """

    name = "walkway-roi"
    version = "1.0"

    class Config(StageConfig):
        beta_deg: float = Field(70.0, description="view angle beta of the walkway model, deg")
        lateral_margin_m: float = Field(0.0, description="ROI margin beyond the floor square's lateral edges, m")
        lane_from_motion: bool = Field(True, description="narrow the ROI laterally to the walking lane seen moving")
        lane_margin_m: float = Field(0.3, description="margin around the moving lane's lateral extent, m")
        static_reflectors: bool = Field(True, description="find reflective scene objects (static saturated blobs)")
        static_threshold_counts: int = Field(30000, description="IR level of the static-reflector search, counts")
        static_min_fraction: float = Field(0.5, description="fraction of sampled frames a static reflector is seen in")
        height_min_m: float = Field(-0.05, description="lowest ROI height above the floor, m")
        height_max_m: float = Field(2.2, description="highest ROI height above the floor, m")
        z_min_m: float = Field(0.5, description="reliable depth range: nearest Z, m")
        z_max_m: float = Field(4.5, description="reliable depth range: farthest Z, m")
        auto_floor: bool = Field(True, description="estimate the floor square by RANSAC when the trial has no corners")
        auto_frames: int = Field(9, description="frames sampled (evenly) for the floor, lane and reflector estimates")
        ransac_threshold_m: float = Field(0.025, description="RANSAC inlier distance to the floor plane, m")
        motion_threshold_m: float = Field(0.15, description="depth change marking moving (subject) pixels, m")
        pixel_offset_px: float = Field(0.5, description="pixel-centre offset of the projection (libfreenect2: 0.5), px")

    @classmethod
    def contract_inputs(cls, n_frames: int) -> dict[str, Frames] | None:
        """Realistic contract-test inputs: a short synthetic walk (no floor corners: RANSAC path)."""
        if n_frames == 0:
            return None
        from kinegait.stages.common.synthetic_markers import WalkerSpec, synth_trial

        tr = synth_trial(WalkerSpec(n_frames=n_frames, seed=3))
        return {"frames": Frames(ir=tr.ir, depth=tr.depth, timestamp_us=tr.timestamp_us)}

    def run(self, ctx: StageContext, **inputs) -> dict[str, Scene]:
        frames: Frames = inputs["frames"]
        cfg = self.config
        k = ctx.trial.intrinsics
        given = ctx.trial.scene.floor_corners_camera_m
        diag: dict = {}
        n = frames.depth.shape[0]
        idx = np.unique(np.linspace(0, n - 1, min(cfg.auto_frames, n)).round().astype(int)) if n else np.zeros(0, int)
        # a few frames spread over the trial (lazy stores: only these are read)
        depth = (np.stack([np.asarray(frames.depth[int(i)]) for i in idx]) * ctx.trial.depth_unit_mm
                 if n else np.zeros((0, frames.depth.shape[1], frames.depth.shape[2])))

        def points_fn(dmm: np.ndarray) -> np.ndarray:
            return depth_to_points(dmm, k, 1.0, cfg.pixel_offset_px)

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
                                                  lane_margin_m=cfg.lane_margin_m)
            source = "ransac"
        params = scene_params(corners, beta_deg=cfg.beta_deg, lateral_margin_m=cfg.lateral_margin_m,
                              height_min_m=cfg.height_min_m, height_max_m=cfg.height_max_m,
                              z_min_m=cfg.z_min_m, z_max_m=cfg.z_max_m)
        params["corners_source"] = source
        if cfg.lane_from_motion and n >= 2:
            lane = lane_width_from_motion(depth, points_fn, params, cfg.motion_threshold_m)
            if lane is not None:
                params["w_min_m"] = max(params["w_min_m"], lane[0] - cfg.lane_margin_m)
                params["w_max_m"] = min(params["w_max_m"], lane[1] + cfg.lane_margin_m)
                params["lane_from_motion_m"] = [lane[0], lane[1]]
        reflectors = np.zeros((0, 3))
        if cfg.static_reflectors and n >= 4:
            ir = np.stack([np.asarray(frames.ir[int(i)]) for i in idx])
            reflectors = static_reflectors(ir, cfg.static_threshold_counts, cfg.static_min_fraction)
        params["static_reflectors_px"] = reflectors.tolist()
        params["pixel_offset_px"] = cfg.pixel_offset_px
        params.update(diag)
        return {"scene": Scene(floor_corners_m=corners, floor_normal=params["normal"],
                               floor_offset_m=params["offset_m"], params=params)}

