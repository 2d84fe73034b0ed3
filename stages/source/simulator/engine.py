"""Simulate one Kinect v2 trial: motion -> camera clock -> rendered frames + exact ground truth.

Motion comes from :func:`gaitgen.generate_gait` / :func:`gaitgen.generate_static` or from a real
capture (:func:`kinegait.stages.common.mocap_io.load_motion` + ``map_to_model``). Trajectories
are resampled (linear interpolation) to the frame timestamps, so the truth is exact at each frame's
own (jittered) time; gaps in a capture stay gaps (visibility code 3).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
from kinegait.stages.common.camera import camera_to_pixel
from kinegait.stages.common.mocap_io import MODEL_MARKERS, Motion
from kinegait.stages.source.simulator.body import (
    Primitives,
    body_from_markers,
    body_primitives,
    mirror_far_leg_markers,
    place_markers_on_body,
    trochanter_markers,
)
from kinegait.stages.source.simulator.gaitgen import Body, GeneratedGait, knee_flexion_deg
from kinegait.stages.source.simulator.render import (
    RayGrid,
    primitive_windows,
    render_body,
    render_spheres,
    render_static,
)
from kinegait.stages.source.simulator.scene import Scene, default_scene
from kinegait.stages.source.simulator.sensor import (
    MAX_DEPTH_MM,
    MIN_DEPTH_MM,
    NoiseBank,
    Sensor,
    SensorParams,
    frame_times,
)

from kinegait.trial import KINECT_V2_DEFAULT_INTRINSICS, Intrinsics

VIS_VISIBLE, VIS_OCCLUDED, VIS_OUTSIDE, VIS_MISSING = 0, 1, 2, 3


@dataclass(frozen=True)
class SimParams:
    """Camera placement, marker size, timing and sensor switches of one simulated recording."""

    distance_m: float = 2.75
    height_m: float = 0.9
    marker_diameter_m: float = 0.025
    rate_hz: float = 30.0
    jitter_us: float = 500.0
    drop_prob: float = 0.01
    width: int = 512
    height: int = 424
    intrinsics: Intrinsics = KINECT_V2_DEFAULT_INTRINSICS
    sensor: SensorParams = field(default_factory=SensorParams)
    block_frames: int = 32


@dataclass
class SimTruth:
    """Ground truth of the kept frames (see the agreed ``truth/`` layout)."""

    marker_position_m: np.ndarray
    marker_px: np.ndarray
    visibility: np.ndarray
    knee_angle_deg: np.ndarray
    distractor_px: np.ndarray
    distractor_position_m: np.ndarray
    attrs: dict[str, Any]
    visible_fraction: np.ndarray | None = None  # (frame, marker) visible share of the marker's disc, 0..1


@dataclass
class PreparedTrial:
    """Everything needed to render: camera-frame trajectories at the kept frames' times."""

    timestamps_us: np.ndarray
    time_s: np.ndarray
    markers_cam: np.ndarray  # (F, 14, 3)
    markers_complete: np.ndarray  # (F, 14, 3) gap-free copy used to render the marker spheres
    prims_cam: Primitives
    scene: Scene
    truth: SimTruth
    n_dropped: int


# ------------------------------------------------------------------------------------ motion prep
def motion_to_gait_lab(motion: Motion) -> tuple[np.ndarray, np.ndarray]:
    """Rotate a model-marker Motion into the gait-lab frame (X forward, Y left, Z up).

    Returns positions (T, 14, 3) and the 3x3 rotation (rows = gait-lab axes in the source frame).
    The line of progression (median pelvis) is moved to Y = 0; the floor is left where it is.
    """
    def axis_vec(a: str) -> np.ndarray:
        a = a.strip().upper()
        v = np.zeros(3)
        v["XYZ".index(a.replace("+", "").replace("-", ""))] = -1.0 if "-" in a else 1.0
        return v

    fwd = axis_vec(motion.progression_axis)
    up = axis_vec(motion.vertical_axis)
    if abs(fwd @ up) > 0.5:
        raise ValueError(f"progression axis {motion.progression_axis} and vertical axis {motion.vertical_axis} coincide")
    left = np.cross(up, fwd)
    Rm = np.stack([fwd, left, up])
    p = motion.positions_m @ Rm.T
    hips = [MODEL_MARKERS.index(n) for n in ("R_HIP", "L_HIP")]
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            mid = np.nanmedian(np.nanmean(p[:, hips, 1], axis=1))
            if not np.isfinite(mid):
                mid = np.nanmedian(p[..., 1])
    p[..., 1] -= mid if np.isfinite(mid) else 0.0
    return p, Rm


def overground_from_treadmill(pos: np.ndarray, rate_hz: float) -> tuple[np.ndarray, float]:
    """Turn a treadmill-like capture (pelvis nearly still, e.g. OpenSim gait2354) into overground
    walking in the gait-lab frame: re-pick the walking axis (the horizontal axis along which the heels
    move most, signed so that toes are ahead of heels) and add the belt speed (median backward
    speed of the lowest foot marker) to every marker. Returns (positions, belt speed m/s); speed 0
    when the capture is already overground (pelvis travels >= 0.5 m)."""
    hips = [MODEL_MARKERS.index(n) for n in ("R_HIP", "L_HIP")]
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            pel = np.nanmean(pos[:, hips], axis=1)
            ok = np.isfinite(pel[:, 0])
            if ok.sum() < 2 or np.ptp(pel[ok, :2], axis=0).max() >= 0.5:
                return pos, 0.0
            heels = pos[:, [MODEL_MARKERS.index("R_HEE"), MODEL_MARKERS.index("L_HEE")]]
            toes = pos[:, [MODEL_MARKERS.index("R_TOE"), MODEL_MARKERS.index("L_TOE")]]
            spread = np.nanstd(heels[..., :2].reshape(-1, 2), axis=0)
            ax = int(np.nanargmax(spread))
            sign = 1.0 if np.nanmean(toes[..., ax] - heels[..., ax]) >= 0 else -1.0
    out = pos.copy()
    if ax == 1:  # walking along Y: rotate +-90 deg about Z so it runs along X
        out[..., 0], out[..., 1] = pos[..., 1], -pos[..., 0]
    out[..., 0] *= sign
    if sign < 0:
        out[..., 1] *= -1.0  # keep a right-handed frame with Z up
    out[..., 1] -= np.nanmedian(np.nanmean(out[:, hips, 1], axis=1))
    feet = out[:, [MODEL_MARKERS.index(n) for n in ("R_HEE", "L_HEE", "R_TOE", "L_TOE")]]
    v = np.diff(feet[..., 0], axis=0) * rate_hz
    low = feet[1:, :, 2] <= np.nanpercentile(feet[..., 2], 30)
    belt = float(-np.nanmedian(v[low])) if np.isfinite(v[low]).any() else 0.0
    out[..., 0] += belt * (np.arange(len(out)) / rate_hz)[:, None]
    return out, belt


def _interp(t_src: np.ndarray, x: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Linear interpolation of (T, ...) samples at times t; NaN propagates (gaps stay gaps)."""
    flat = x.reshape(len(t_src), -1)
    idx = np.clip(np.searchsorted(t_src, t) - 1, 0, len(t_src) - 2)
    w = ((t - t_src[idx]) / (t_src[idx + 1] - t_src[idx]))[:, None]
    out = flat[idx] * (1 - w) + flat[idx + 1] * w
    return out.reshape((len(t), *x.shape[1:]))


def _steps_strides_from_events(events: list[dict[str, Any]], heel_x: dict[str, np.ndarray], t: np.ndarray
                               ) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Step / stride truth of a real capture (definitions of ../shared/data/README.md, A-P distances)."""
    hs = sorted((e["time_s"], e["side"]) for e in events if e["kind"] == "heel_strike")

    def hx(side: str, tv: float) -> float | None:
        v = float(np.interp(tv, t, heel_x[side])) if np.isfinite(heel_x[side]).any() else np.nan
        return v if np.isfinite(v) else None

    steps = []
    for (ta, sa), (tb, sb) in itertools.pairwise(hs):
        if sa == sb:
            continue
        a, b = hx(sb, tb), hx(sa, tb)
        steps.append({"side": sb, "start_s": ta, "end_s": tb, "length_m": (a - b) if a is not None and b is not None else None})
    strides = []
    for side in "LR":
        own = [tv for tv, s in hs if s == side]
        for ta, tb in itertools.pairwise(own):
            if not 0.6 <= tb - ta <= 1.8:
                continue
            tos = [e["time_s"] for e in events if e["side"] == side and e["kind"] == "toe_off" and ta < e["time_s"] < tb]
            a, b = hx(side, ta), hx(side, tb)
            d = tb - ta
            st = tos[0] - ta if tos else None
            strides.append({"side": side, "start_s": ta, "end_s": tb, "length_m": (b - a) if a is not None and b is not None else None,
                            "duration_s": d, "stance_s": st, "swing_s": (d - st) if st is not None else None,
                            "stance_pct": 100 * st / d if st is not None else None,
                            "swing_pct": 100 * (d - st) / d if st is not None else None})
    strides.sort(key=lambda s: s["start_s"])
    return steps, strides


def prepare(source: GeneratedGait | Motion, params: SimParams, seed: int) -> PreparedTrial:
    """Resample the motion to the Kinect clock, place the camera, build body primitives and truth."""
    rng = np.random.default_rng(seed)
    R = params.marker_diameter_m / 2
    if isinstance(source, GeneratedGait):
        motion = source.motion
        pos_lab = motion.positions_m
        body: Body = source.body
        knee_src = source.knee_angle_deg
        events, steps, strides = source.events, source.steps, source.strides
        motion_source = f"generated:{source.params.get('pattern')}:seed={source.params.get('seed')}"
        subject = dict(source.body.dims)
    else:
        motion = source
        if list(motion.names) != list(MODEL_MARKERS):
            raise ValueError("motion must hold the 14 model markers (use mocap_io.map_to_model first)")
        pos_lab, _ = motion_to_gait_lab(motion)
        pos_lab, belt = overground_from_treadmill(pos_lab, motion.rate_hz)
        # The model's far-leg markers face the camera (see gaitgen.markers_from_joints).
        pos_lab = mirror_far_leg_markers(pos_lab, R)
        hip_src = " ".join(motion.meta.get("marker_sources", {}).get("R_HIP", [])).upper()
        hip_kind = "asis" if "ASI" in hip_src else "joint_centre" if "HJC" in hip_src else "trochanter"
        body = body_from_markers(pos_lab, motion.rate_hz, R, hip_marker=hip_kind)
        # The method's protocol has skin-mounted markers on the surface facing the camera; lab markers on
        # wands or beside the body's capsules are moved there along Y (X, Z kept); the knee truth follows.
        pos_lab = place_markers_on_body(pos_lab, body, R)
        if hip_kind == "joint_centre":  # a virtual point inside the pelvis: the protocol's trochanter marker
            pos_lab = trochanter_markers(pos_lab, body, R)
        idx = {n: MODEL_MARKERS.index(n) for n in MODEL_MARKERS}
        knee_src = np.stack([knee_flexion_deg(pos_lab[:, idx[f"{s}_HIP"]], pos_lab[:, idx[f"{s}_KNE"]],
                                              pos_lab[:, idx[f"{s}_ANK"]]) for s in "LR"], axis=1)
        events = list(motion.events)
        heel = {s: (pos_lab[:, idx[f"{s}_HEE"], 0] if np.isfinite(pos_lab[:, idx[f"{s}_HEE"], 0]).any()
                    else pos_lab[:, idx[f"{s}_ANK"], 0]) for s in "LR"}
        steps, strides = _steps_strides_from_events(events, heel, motion.time_s)
        motion_source = f"{motion.meta.get('format', 'motion')}:{motion.meta.get('path', '')}"
        if belt:
            motion_source += f" (treadmill-like; belt speed {belt:.2f} m/s added)"
        subject = dict(body.dims)
    t_src = np.arange(pos_lab.shape[0]) / motion.rate_hz
    duration = float(t_src[-1])
    n_nominal = int(np.floor(duration * params.rate_hz)) + 1
    ts_all, keep = frame_times(n_nominal, params.rate_hz, rng, params.jitter_us, params.drop_prob)
    t_all = (ts_all - ts_all[0]) / 1e6
    keep &= t_all <= duration
    ts, t = ts_all[keep], t_all[keep]
    n_dropped = int((t_all <= duration).sum() - keep.sum())

    # Camera centred on the pelvis' mean position along the walkway.
    pel = np.nanmean(np.stack([body.joints["R_hip"], body.joints["L_hip"]]), axis=0)
    cx = float(0.5 * (np.nanmin(pel[:, 0]) + np.nanmax(pel[:, 0])))
    scene = default_scene(cx, params.distance_m, params.height_m)
    cam = scene.camera

    mk_lab = _interp(t_src, pos_lab, t)
    complete = mk_lab.copy()
    # Spheres are rendered where the capture has them only; the body uses the gap-filled skeleton.
    markers_cam = cam.to_camera(mk_lab)
    joints_t = {k: _interp(t_src, v, t) for k, v in body.joints.items()}
    prims = body_primitives(Body(joints_t, body.radii, body.dims))
    prims_cam = Primitives(
        [(n, cam.to_camera(a), cam.to_camera(b), r, al) for n, a, b, r, al in prims.capsules],
        [(n, cam.to_camera(c), ax @ cam.rotation.T, h, al) for n, c, ax, h, al in prims.boxes],
    )
    knee = _interp(t_src, knee_src, t)
    px = camera_to_pixel(markers_cam, params.intrinsics).astype(np.float32)
    vis = np.zeros(markers_cam.shape[:2], np.int8)
    missing = ~np.isfinite(markers_cam).all(axis=2)
    z = markers_cam[..., 2]
    with np.errstate(invalid="ignore"):
        outside = ~((px[..., 0] >= -0.5) & (px[..., 0] < params.width - 0.5) & (px[..., 1] >= -0.5)
                    & (px[..., 1] < params.height - 0.5) & (z * 1000 > MIN_DEPTH_MM) & (z * 1000 <= MAX_DEPTH_MM))
    vis[outside] = VIS_OUTSIDE
    vis[missing] = VIS_MISSING
    px[missing] = np.nan
    dist_cam = cam.to_camera(scene.distractors_lab_m)
    dist_px = camera_to_pixel(dist_cam, params.intrinsics).astype(np.float32)
    t_end = float(t[-1]) if len(t) else 0.0
    ev = [dict(e) for e in events if 0.0 <= e["time_s"] <= t_end]
    st = [dict(s) for s in steps if s["start_s"] >= 0.0 and s["end_s"] <= t_end]
    sd = [dict(s) for s in strides if s["start_s"] >= 0.0 and s["end_s"] <= t_end]
    attrs = {"labels": list(MODEL_MARKERS), "events": ev, "steps": st, "strides": sd,
             "marker_diameter_m": params.marker_diameter_m, "motion_source": motion_source,
             "walking_direction": "+X", "subject_model": subject, "far_leg_markers": "medial (facing the camera)", "n_dropped_frames": n_dropped,
             "camera_distance_m": params.distance_m, "camera_height_m": params.height_m,
             "camera_position_lab_m": cam.position_lab_m.tolist(), "lab_to_camera": cam.rotation.tolist(),
             "visibility_codes": {"0": "visible", "1": "occluded", "2": "outside view / out of range, or cut by the image's border with less than "
                                  "half of its disc seen in the image",
                                  "3": "missing in the motion capture"}}
    truth = SimTruth(markers_cam, px, vis, knee, dist_px, dist_cam, attrs,
                     np.zeros(markers_cam.shape[:2], np.float32))
    return PreparedTrial(ts, t, markers_cam, complete, prims_cam, scene, truth, n_dropped)


# ------------------------------------------------------------------------------------ rendering
@lru_cache(maxsize=4)
def _static_setup(intr: Intrinsics, width: int, height: int, distance_m: float, height_m: float,
                  sensor_params: SensorParams) -> tuple[RayGrid, Any, Sensor]:
    """Ray tables, the static background image and its sensor terms. The default scene is laid
    out relative to the camera, so its camera-frame image depends only on these arguments."""
    rays = RayGrid.create(intr, width, height)
    scene = default_scene(0.0, distance_m, height_m)
    static = render_static(scene, rays)
    sensor = Sensor(static.z, static.cos, static.albedo, sensor_params, None, intr.fx)  # type: ignore[arg-type]
    return rays, static, sensor


def render_frames(prep: PreparedTrial, params: SimParams, seed: int) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Yield (ir, depth, timestamp_us) blocks of ``params.block_frames`` frames; fills the truth's
    occlusion codes (visible / occluded) as it goes."""
    rays, static, sensor0 = _static_setup(params.intrinsics, params.width, params.height, params.distance_m,
                                          params.height_m, params.sensor)
    rng = np.random.default_rng(seed + 7919)
    sensor = sensor0.with_bank(NoiseBank(rng, params.width * params.height))
    R = params.marker_diameter_m / 2
    F = len(prep.timestamps_us)
    vis = prep.truth.visibility
    H, W = params.height, params.width
    dist = prep.truth.distractor_position_m
    M = len(MODEL_MARKERS)
    radii = np.full(M, R)
    d_radii = np.full(len(dist), prep.scene.distractor_radius_m)
    all_radii = np.concatenate([radii, d_radii])
    windows = primitive_windows(prep.prims_cam, params.intrinsics, W, H)
    Z = np.empty_like(static.z)
    C = np.empty_like(static.cos)
    A = np.empty_like(static.albedo)
    for a in range(0, F, params.block_frames):
        b = min(a + params.block_frames, F)
        ir_blk = np.empty((b - a, H, W), np.uint16)
        d_blk = np.empty((b - a, H, W), np.uint16)
        for i in range(a, b):
            # Reused buffers: no allocation (and page faults) of full frames per frame.
            np.copyto(Z, static.z)
            np.copyto(C, static.cos)
            np.copyto(A, static.albedo)
            window = render_body(prep.prims_cam, i, rays, Z, C, A, windows)
            fps = render_spheres(np.concatenate([prep.markers_cam[i], dist]), all_radii, rays, Z)
            spheres = [fp for fp in fps if fp is not None]
            for m in range(M):
                fp = fps[m]
                if fp is not None and prep.truth.visible_fraction is not None:
                    prep.truth.visible_fraction[i, m] = fp.visible_fraction
                if vis[i, m] == VIS_VISIBLE and (fp is None or fp.visible_fraction < 0.5):
                    vis[i, m] = VIS_OCCLUDED
                elif vis[i, m] == VIS_VISIBLE and fp is not None and fp.seen_fraction < 0.5:
                    # (simulator 7) at least half unoccluded, but the part the camera sees is not:
                    # a disc cut by the image's border (its in-image part hidden, or most of it beyond)
                    vis[i, m] = VIS_OUTSIDE
            sensor.frame(Z, C, A, window, spheres, out_depth=d_blk[i - a], out_ir=ir_blk[i - a])
        yield ir_blk, d_blk, prep.timestamps_us[a:b]
