"""A small, self-contained synthetic marker-walking generator for tests and benchmarks.

Not the project's simulator (``stages/source/simulator``): a compact renderer of Kinect-v2-like
IR + depth frames of a sagittal stick-figure walker carrying the 14 model markers, so the image
stages can be tested on data the project generates itself. Truth arrays follow the team's
``truth/`` layout (camera frame, metres; pixels (u, v); visibility codes 0 visible, 1 occluded,
2 outside view).

Rendering model (shared reference kinect_v2.md, sections 1.4, 1.5, 2.1):

* static background: floor plane ``Y = camera_height_m`` and a back wall at ``wall_z_m``; IR
  falls as 1/z^2; depth noise sigma_z of Fankhauser et al. (2015);
* body: thick segments (torso, thighs, shanks, feet) z-buffered far to near;
* markers: spheres rendered as discs of IR 65535 and depth 0 (the driver's saturation path) with
  anti-aliased IR edges; a marker hidden behind a nearer body segment is not drawn (code 1);
* distractors: reflective discs on the back wall, near the camera (< 0.5 m) and on the floor
  outside the walkway; isolated hot pixels as noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from kinegait.stages.common.camera import LIBFREENECT2_PIXEL_OFFSET, camera_to_pixel, ray_table
from kinegait.stages.common.sagittal import MODEL_LABELS

from kinegait.trial import KINECT_V2_DEFAULT_INTRINSICS, Intrinsics

__all__ = ["MARKER_LABELS", "SynthTrial", "WalkerSpec", "fankhauser_sigma_mm", "synth_trial"]

MARKER_LABELS: list[str] = list(MODEL_LABELS)  # the method's markers, in array order
# lateral offset of each marker from the walking line, m (right side is nearer the camera)
_LATERAL_M = np.array([0.20, 0.17, 0.15, 0.10, 0.08, 0.05, 0.07])


def fankhauser_sigma_mm(z_m: np.ndarray, theta_rad: float = 0.0) -> np.ndarray:
    """Axial Kinect v2 depth noise, Fankhauser et al. 2015: 1.5 - 0.5 z + 0.3 z^2 + 0.1 z^1.5 t^2/(pi/2-t)^2 (mm)."""
    z = np.asarray(z_m, np.float64)
    return 1.5 - 0.5 * z + 0.3 * z * z + 0.1 * z**1.5 * theta_rad**2 / (np.pi / 2 - theta_rad) ** 2


@dataclass(frozen=True)
class WalkerSpec:
    """Parameters of one synthetic trial (lengths in m, speed in m/s, angles in deg)."""

    distance_m: float = 2.5
    camera_height_m: float = 0.85
    wall_z_m: float = 4.2
    n_frames: int = 60
    rate_hz: float = 30.0
    speed_m_s: float = 1.1
    cadence_hz: float = 0.9
    start_x_m: float = -1.2
    direction: int = 1
    hip_height_m: float = 0.92
    thigh_m: float = 0.44
    shank_m: float = 0.43
    trunk_m: float = 0.52
    marker_diameter_m: float = 0.025
    knee_peak_deg: tuple[float, float] = (60.0, 60.0)  # (L, R) swing-phase peak flexion
    hip_range_deg: tuple[float, float] = (35.0, 35.0)
    distractors: bool = True
    hot_pixels: int = 4
    noise: bool = True
    seed: int = 0
    intrinsics: Intrinsics = KINECT_V2_DEFAULT_INTRINSICS
    pixel_offset_px: float = LIBFREENECT2_PIXEL_OFFSET


@dataclass
class SynthTrial:
    """Frames and truth of a synthetic trial (truth in the shared ``truth/`` layout)."""

    ir: np.ndarray
    depth: np.ndarray
    timestamp_us: np.ndarray
    truth: dict[str, np.ndarray]
    attrs: dict = field(default_factory=dict)
    floor_corners_m: np.ndarray = field(default_factory=lambda: np.zeros((4, 3)))


def _joint_angles(phase: np.ndarray, knee_peak: float, hip_range: float) -> tuple[np.ndarray, ...]:
    """Hip flexion, knee flexion and foot pitch (rad) over the gait phase (0 = heel strike)."""
    hip = np.radians(hip_range / 2 * np.cos(2 * np.pi * phase) + 3.0)
    knee = np.radians(5 + 0.25 * knee_peak * np.exp(-((phase - 0.15) / 0.08) ** 2)
                      + (knee_peak - 5) * np.exp(-((phase - 0.72) / 0.11) ** 2))
    pitch = np.radians(-15 * np.exp(-((phase - 0.6) / 0.08) ** 2))  # plantarflexion near toe off
    return hip, knee, pitch


def _walker_sagittal(spec: WalkerSpec, t: np.ndarray) -> np.ndarray:
    """Marker positions (T, 14, 2) in (forward, up) m relative to the walking line, floor at up=0."""
    n = len(t)
    out = np.zeros((n, 14, 2))
    x_pelvis = spec.start_x_m * spec.direction + spec.direction * spec.speed_m_s * t
    up_pelvis = spec.hip_height_m + 0.015 * np.cos(4 * np.pi * spec.cadence_hz * t)
    for side, (knee_peak, hip_range, phase0) in enumerate(
            [(spec.knee_peak_deg[1], spec.hip_range_deg[1], 0.0), (spec.knee_peak_deg[0], spec.hip_range_deg[0], 0.5)]):
        phase = (spec.cadence_hz * t + phase0) % 1.0
        hip, knee, pitch = _joint_angles(phase, knee_peak, hip_range)
        fwd = np.zeros(n)
        hx, hy = fwd, up_pelvis
        kx, ky = hx + spec.thigh_m * np.sin(hip), hy - spec.thigh_m * np.cos(hip)
        sh = hip - knee
        ax, ay = kx + spec.shank_m * np.sin(sh), ky - spec.shank_m * np.cos(sh)
        c, s = np.cos(pitch), np.sin(pitch)
        heel = (ax + c * -0.06 - s * -0.03, ay + s * -0.06 + c * -0.03)
        toe = (ax + c * 0.15 - s * -0.04, ay + s * 0.15 + c * -0.04)
        base = 7 * side
        pts = [(hx + 0.03, hy + spec.trunk_m), (hx, hy), (hx + 0.5 * (kx - hx) + 0.02, hy + 0.5 * (ky - hy)),
               (kx, ky), (ax, ay), heel, toe]
        for j, (px, py) in enumerate(pts):
            out[:, base + j, 0] = px
            out[:, base + j, 1] = py
    # keep the lowest foot marker on the floor (plus the marker radius)
    low = out[:, [4, 5, 6, 11, 12, 13], 1].min(axis=1) - spec.marker_diameter_m / 2 - 0.005
    out[..., 1] -= low[:, None]
    out[..., 0] = out[..., 0] * spec.direction + x_pelvis[:, None]
    return out


def _disc_coverage(cu: float, cv: float, r: float, u0: int, v0: int, w: int, h: int, ss: int = 4) -> np.ndarray:
    off = (np.arange(ss) + 0.5) / ss - 0.5
    vv, uu = np.mgrid[v0:v0 + h, u0:u0 + w]
    du = uu[..., None, None] + off[None, None, None, :] - cu
    dv = vv[..., None, None] + off[None, None, :, None] - cv
    return ((du * du + dv * dv) <= r * r).mean(axis=(2, 3))


def synth_trial(spec: WalkerSpec = WalkerSpec()) -> SynthTrial:
    """Render a synthetic walking trial; see the module docstring for the model."""
    rng = np.random.default_rng(spec.seed)
    k = spec.intrinsics
    hgt, wid = 424, 512
    n = spec.n_frames
    t = np.arange(n) / spec.rate_hz
    sag = _walker_sagittal(spec, t)
    lateral = np.concatenate([-_LATERAL_M, _LATERAL_M])  # right side nearer the camera
    pos = np.stack([sag[..., 0], spec.camera_height_m - sag[..., 1],
                    np.broadcast_to(spec.distance_m + lateral, (n, 14))], axis=-1)
    px = camera_to_pixel(pos, k, spec.pixel_offset_px)
    radius_m = spec.marker_diameter_m / 2

    # static background
    rays = ray_table(k, wid, hgt, spec.pixel_offset_px)
    with np.errstate(divide="ignore", invalid="ignore"):
        z_floor = np.where(rays[..., 1] > 1e-6, spec.camera_height_m / rays[..., 1], np.inf)
    z_bg = np.minimum(z_floor, spec.wall_z_m)
    ir_bg = np.clip(1800.0 / np.maximum(z_bg, 0.3) ** 2, 0, 60000)

    # distractors: wall (outside the walkway depth), near the camera, on the floor behind the walkway
    dis_pos = np.array([[0.6, spec.camera_height_m - 1.3, spec.wall_z_m - 0.01],
                        [-1.0, spec.camera_height_m - 0.4, spec.wall_z_m - 0.01],
                        [0.15, -0.05, 0.42],
                        [-0.5, spec.camera_height_m - 0.01, spec.wall_z_m - 0.25]]) if spec.distractors else np.zeros((0, 3))
    dis_px = camera_to_pixel(dis_pos, k, spec.pixel_offset_px) if len(dis_pos) else np.zeros((0, 2))

    ir = np.empty((n, hgt, wid), np.uint16)
    depth = np.empty((n, hgt, wid), np.uint16)
    vis = np.zeros((n, 14), np.int8)
    seg_idx = [(0, 1), (1, 3), (3, 4), (5, 6), (4, 6)]
    for f in range(n):
        zbuf = z_bg.copy()
        irf = ir_bg.copy()
        # body segments, far (left) side first; torso after the left leg
        for side in (1, 0):
            b = 7 * side
            for a, c in seg_idx:
                if side == 1 and a == 0:
                    continue  # left torso drawn as part of the right torso
                za = max(pos[f, b + a, 2], pos[f, b + c, 2]) + radius_m + (0.04 if a == 0 else 0.0)
                thick_m = {0: 0.30, 1: 0.13, 3: 0.07, 4: 0.07}.get(a, 0.09)
                thick = max(2, int(np.rint(k.fx * thick_m / za)))
                mask = np.zeros((hgt, wid), np.uint8)
                p0 = np.round(px[f, b + a] * 4).astype(int)
                p1 = np.round(px[f, b + c] * 4).astype(int)
                cv2.line(mask, tuple(int(x) for x in p0), tuple(int(x) for x in p1), 1, thick, cv2.LINE_8, shift=2)
                sel = (mask > 0) & (za < zbuf)
                zbuf[sel] = za
                irf[sel] = 2600.0 / za**2
        dep = zbuf.copy()
        if spec.noise:
            dep = dep + rng.standard_normal(dep.shape) * fankhauser_sigma_mm(np.minimum(dep, 5.0)) / 1000.0
            irf = irf + rng.standard_normal(irf.shape) * np.sqrt(np.maximum(irf, 1.0)) * 2.0
        dep_mm = np.where((dep >= 0.5) & (dep <= 4.5), np.round(dep * 1000.0), 0.0)
        # markers, far to near (nearer markers overwrite)
        order = np.argsort(-pos[f, :, 2])
        for m in order:
            cu, cv = px[f, m]
            r = k.fx * radius_m / pos[f, m, 2]
            if not (0 <= cu < wid - 0.5 and 0 <= cv < hgt - 0.5):
                vis[f, m] = 2
                continue
            iu, iv = int(np.rint(cu)), int(np.rint(cv))
            # hidden when a nearer body surface covers the centre (left shoulder/hip: the trunk)
            if zbuf[iv, iu] < pos[f, m, 2] - 0.02 or m in (7, 8):
                vis[f, m] = 1
                continue
            # the limb's skin around the marker (segments are drawn flat; markers sit on the skin)
            z_skin = pos[f, m, 2] + radius_m
            rp = int(np.ceil(3.0 * r))
            v0p, v1p, u0p, u1p = max(iv - rp, 0), min(iv + rp + 1, hgt), max(iu - rp, 0), min(iu + rp + 1, wid)
            vv, uu = np.mgrid[v0p:v1p, u0p:u1p]
            patch = ((vv - cv) ** 2 + (uu - cu) ** 2 <= (3.0 * r) ** 2) & (zbuf[v0p:v1p, u0p:u1p] > z_skin - 0.03)
            zbuf[v0p:v1p, u0p:u1p][patch] = z_skin
            skin = z_skin + (rng.standard_normal(patch.sum()) * fankhauser_sigma_mm(z_skin) / 1000.0 if spec.noise else 0)
            dep_mm[v0p:v1p, u0p:u1p][patch] = np.round(skin * 1000.0)
            _stamp(irf, dep_mm, cu, cv, r)
        for d in range(len(dis_pos)):
            iu, iv = int(np.rint(dis_px[d, 0])), int(np.rint(dis_px[d, 1]))
            if 0 <= iu < wid and 0 <= iv < hgt and zbuf[iv, iu] >= dis_pos[d, 2] - 0.05:  # not behind the walker
                _stamp(irf, dep_mm, dis_px[d, 0], dis_px[d, 1], k.fx * 0.02 / dis_pos[d, 2])
        for _ in range(spec.hot_pixels):
            hv, hu = rng.integers(5, hgt - 5), rng.integers(5, wid - 5)
            irf[hv, hu] = 65535.0
        ir[f] = np.clip(np.round(irf), 0, 65535).astype(np.uint16)
        depth[f] = dep_mm.astype(np.uint16)

    floor_y = spec.camera_height_m
    half = abs(spec.start_x_m) + 0.2
    corners = np.array([[-half, floor_y, spec.distance_m - 0.6], [half, floor_y, spec.distance_m - 0.6],
                        [half, floor_y, spec.distance_m + 0.6], [-half, floor_y, spec.distance_m + 0.6]])
    truth = {"marker_position_m": pos, "marker_px": px.astype(np.float32), "visibility": vis,
             "distractor_px": dis_px.astype(np.float32), "distractor_position_m": dis_pos}
    attrs = {"labels": list(MARKER_LABELS), "marker_diameter_m": spec.marker_diameter_m,
             "motion_source": "synthetic_markers", "walking_direction": "+X" if spec.direction > 0 else "-X",
             "subject_model": {"D0": spec.trunk_m, "D1": spec.thigh_m / 2, "D2": spec.thigh_m / 2,
                               "W": 0.3}}
    ts = (np.arange(n, dtype=np.int64) * round(1e6 / spec.rate_hz)) + 5_000_000
    return SynthTrial(ir=ir, depth=depth, timestamp_us=ts, truth=truth, attrs=attrs, floor_corners_m=corners)


def _stamp(irf: np.ndarray, dep_mm: np.ndarray, cu: float, cv: float, r: float) -> None:
    """Draw a saturated reflector disc (IR 65535, depth 0) with anti-aliased IR edge."""
    hgt, wid = irf.shape
    u0, v0 = int(np.floor(cu - r - 1)), int(np.floor(cv - r - 1))
    u1, v1 = int(np.ceil(cu + r + 2)), int(np.ceil(cv + r + 2))
    u0c, v0c, u1c, v1c = max(u0, 0), max(v0, 0), min(u1, wid), min(v1, hgt)
    if u1c <= u0c or v1c <= v0c:
        return
    cov = _disc_coverage(cu, cv, r, u0c, v0c, u1c - u0c, v1c - v0c)
    win = irf[v0c:v1c, u0c:u1c]
    irf[v0c:v1c, u0c:u1c] = cov * 65535.0 + (1 - cov) * win
    d = dep_mm[v0c:v1c, u0c:u1c]
    d[cov > 0.25] = 0.0
