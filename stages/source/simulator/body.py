"""The subject's body as capsules and boxes around the skeleton (lab frame, metres).

For generated gait the skeleton comes from :mod:`gaitgen`. For real motion capture it is derived
from the 14 model markers (:func:`body_from_markers`): joint centres are the markers moved
medially by the marker radius plus a segment half-width, gaps are interpolated for the body only
(the markers' truth keeps its gaps), and arms swing opposite to the ipsilateral leg. The leg
markers are then moved along Y onto that body's surface facing the camera
(:func:`place_markers_on_body`), as the Kinect method's skin-mounted protocol has them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from kinegait.stages.common.mocap_io import MODEL_MARKERS
from kinegait.stages.source.simulator.gaitgen import Body

#: Relative IR reflectance of skin/clothing (assumed; dark trousers reflect less near-IR than skin).
ALBEDO = {"trunk": 0.55, "thigh": 0.40, "shank": 0.40, "foot": 0.30, "upper_arm": 0.55, "forearm": 0.60,
          "hand": 0.65, "head": 0.60, "neck": 0.60}


@dataclass
class Primitives:
    """Per-frame body primitives in the lab frame.

    ``capsules``: list of (name, A (T, 3), B (T, 3), radius m, albedo);
    ``boxes``: list of (name, centre (T, 3), axes (T, 3, 3) rows = unit box axes, half sizes (3,), albedo).
    """

    capsules: list[tuple[str, np.ndarray, np.ndarray, float, float]]
    boxes: list[tuple[str, np.ndarray, np.ndarray, np.ndarray, float]]


#: Greater trochanter (its skin marker's surface point) lateral of the hip joint centre, m at 1.75 m stature
TROCHANTER_LATERAL_M = 0.08

def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def body_primitives(body: Body) -> Primitives:
    """Capsules for limbs/head/neck and two oriented boxes (pelvis, thorax) for the trunk."""
    j, r = body.joints, body.radii
    caps: list[tuple[str, np.ndarray, np.ndarray, float, float]] = []
    for s in "RL":
        caps += [
            (f"{s}_thigh", j[f"{s}_hip"], j[f"{s}_knee"], r["thigh"], ALBEDO["thigh"]),
            (f"{s}_shank", j[f"{s}_knee"], j[f"{s}_ankle"], r["shank"], ALBEDO["shank"]),
            (f"{s}_foot", j[f"{s}_heel"], j[f"{s}_toe"], r["foot"], ALBEDO["foot"]),
            (f"{s}_upper_arm", j[f"{s}_shoulder"], j[f"{s}_elbow"], r["upper_arm"], ALBEDO["upper_arm"]),
            (f"{s}_forearm", j[f"{s}_elbow"], j[f"{s}_wrist"], r["forearm"], ALBEDO["forearm"]),
            (f"{s}_hand", j[f"{s}_wrist"], j[f"{s}_hand"], r["hand"], ALBEDO["hand"]),
        ]
    caps.append(("neck", j["neck"], j["head"] - 0.6 * r["head"] * _unit(j["head"] - j["neck"]), r["neck"], ALBEDO["neck"]))
    caps.append(("head", j["head"], j["head"] + 1e-4, r["head"], ALBEDO["head"]))
    # Trunk boxes: axis 0 forward, axis 1 left, axis 2 along the trunk (pelvis -> neck).
    up = _unit(j["neck"] - j["pelvis"])
    lat = _unit(j["L_hip"] - j["R_hip"])
    lat = _unit(lat - np.sum(lat * up, axis=-1, keepdims=True) * up)
    fwd = np.cross(lat, up)
    axes = np.stack([fwd, lat, up], axis=1)
    trunk = np.linalg.norm(j["neck"] - j["pelvis"], axis=-1).mean()
    hd = r["trunk_half_depth"]
    pel_h = 0.5 * (0.35 * trunk + 0.08)
    pel_c = j["pelvis"] + up * (0.35 * trunk - pel_h - 0.0)
    tho_h = 0.5 * (0.68 * trunk)
    tho_c = j["pelvis"] + up * (0.30 * trunk + tho_h)
    boxes = [
        ("pelvis", pel_c, axes, np.array([0.85 * hd, r["pelvis_half_width"], pel_h]), ALBEDO["trunk"]),
        ("thorax", tho_c, axes, np.array([hd, r["chest_half_width"], tho_h]), ALBEDO["trunk"]),
    ]
    return Primitives(caps, boxes)


def _fill_gaps(x: np.ndarray) -> np.ndarray:
    """Linear interpolation over NaN samples of a (T, 3) trajectory; edges held; all-NaN stays NaN."""
    out = x.copy()
    ok = np.isfinite(x[:, 0])
    if ok.sum() == 0:
        return out
    t = np.arange(len(x))
    for k in range(3):
        out[:, k] = np.interp(t, t[ok], x[ok, k])
    return out


def pelvis_midline_y(hips_y: np.ndarray) -> np.ndarray:
    """Lateral (Y, m) pelvis midline per sample from the right and left hip markers' Y (T, 2): their
    mean; where one is missing, the other shifted by half their median separation (version 8); where
    both are, the trial's median midline (0 without any).

    Version 7 took the mean of the markers present, so where one hip marker was missing in the
    capture the midline jumped to the other, half the pelvis width (~0.12 m), and with it the far
    leg's mirrored markers (the s09 render's far knee, femur, ankle and toe moved 0.12 m in depth
    between two frames at its start and at its end, and 16 px in the image).
    """
    y = np.asarray(hips_y, np.float64)
    both = np.isfinite(y).all(axis=1)
    half = 0.5 * float(np.median(y[both, 1] - y[both, 0])) if both.any() else 0.0
    mid = np.where(both, y.mean(axis=1), np.where(np.isfinite(y[:, 0]), y[:, 0] + half, y[:, 1] - half))
    ok = np.isfinite(mid)
    return np.where(ok, mid, float(np.median(mid[ok])) if ok.any() else 0.0)


def mirror_far_leg_markers(markers_lab: np.ndarray, marker_radius_m: float, height_m: float = 1.75) -> np.ndarray:
    """Put the left leg's lateral markers (FEM, KNE, ANK, TOE) on the medial surface of the left leg,
    facing a camera on the subject's right, as the generated markers are. Gait-lab frame (X forward,
    Y left, Z up); returns a copy.

    The left leg's axis is taken at the hip-joint half-separation (0.05 H) left of the pelvis
    midline (:func:`pelvis_midline_y`), because lateral markers on wands or clusters say little
    about where the skin is; X and Z (the sagittal motion) are kept.
    """
    out = markers_lab.copy()
    sc = height_m / 1.75
    hips = markers_lab[:, [MODEL_MARKERS.index("R_HIP"), MODEL_MARKERS.index("L_HIP")], 1]
    axis_y = pelvis_midline_y(hips) + 0.05 * height_m
    off = {"L_FEM": 0.058, "L_KNE": 0.060, "L_ANK": 0.047, "L_TOE": 0.04}
    for n, o in off.items():
        j = MODEL_MARKERS.index(n)
        ok = np.isfinite(out[:, j, 1])
        out[ok, j, 1] = axis_y[ok] - (o * sc + marker_radius_m)
    return out


#: The capsules (of the marker's own leg) that a skin-mounted marker is put on, by model marker.
SKIN_MARKER_SEGMENTS: dict[str, tuple[str, ...]] = {"FEM": ("thigh",), "ANK": ("shank", "foot"), "HEE": ("foot",),
                                                    "TOE": ("foot",)}


def place_markers_on_body(markers_lab: np.ndarray, body: Body, marker_radius_m: float) -> np.ndarray:
    """Move the leg markers of a real capture onto the simulated body's surface facing the camera.

    The Kinect method's protocol has skin-mounted markers on the surface facing the camera (on the
    subject's right, at -Y): lateral on the near leg, medial on the far leg, as
    :func:`gaitgen.markers_from_joints` places them, so that the depth restored from the surface
    around a marker is the marker's. Gait labs often do not: thigh markers on wands float
    centimetres off the thigh (the camera sees the thigh behind them: restored depth too far), and
    the capsules that :func:`body_from_markers` builds do not pass under each marker as the skin
    does (an ankle marker inside the foot capsule, a toe marker on the foot's midline beside it:
    the surface around the marker is nearer than the marker, restored depth too near).

    Rule, per marker of :data:`SKIN_MARKER_SEGMENTS` (FEM, ANK, HEE, TOE of both legs) and frame:
    on each listed capsule of the marker's leg, the axis point nearest the marker in the sagittal
    (X-Z) plane gives the capsule's surface extreme towards the camera (axis Y minus the capsule
    radius; the lateral malleolus, a lateral thigh or 5th-metatarsal marker sits on that extreme);
    the marker centre is put one marker radius in front of the nearest such extreme (smallest Y).
    Only capsules under the marker's sphere in the sagittal view count (axis within radius +
    marker radius in X-Z); a marker with none keeps its place (a wand held in front of the thigh;
    a posterior heel marker behind the heel, as the generated one). Only Y (the camera's depth
    direction) changes: X and Z, hence step lengths, events and sagittal knee angles, are the
    lab's. Knee and hip markers are kept (the body's knee and hip joints are built from them).

    ``markers_lab`` (T, 14, 3) and ``body`` (joints at the same T samples) in the gait-lab frame
    (X forward, Y left, Z up), metres; NaN samples stay NaN. Returns a copy.
    """
    caps = {n: (a, b, r) for n, a, b, r, _ in body_primitives(body).capsules}
    R = marker_radius_m
    out = markers_lab.copy()
    xz = [0, 2]
    for s in "RL":
        for key, segs in SKIN_MARKER_SEGMENTS.items():
            j = MODEL_MARKERS.index(f"{s}_{key}")
            p = markers_lab[:, j]
            y = np.full(len(p), np.inf)
            for seg in segs:
                a, b, r = caps[f"{s}_{seg}"]
                ab, ap = (b - a)[:, xz], (p - a)[:, xz]
                with np.errstate(invalid="ignore"):
                    t = np.clip(np.sum(ap * ab, axis=1) / np.maximum(np.sum(ab * ab, axis=1), 1e-12), 0.0, 1.0)
                c = a + t[:, None] * (b - a)
                under = np.linalg.norm(p[:, xz] - c[:, xz], axis=1) <= r + R  # NaN -> False
                y = np.where(under, np.minimum(y, c[:, 1] - r - R), y)
            ok = np.isfinite(y)
            out[ok, j, 1] = y[ok]
    return out


def trochanter_markers(markers_lab: np.ndarray, body: Body, marker_radius_m: float) -> np.ndarray:
    """Skin hip markers for a capture whose hip markers are virtual joint centres (OpenCap's
    R_HJC / L_HJC): a point inside the pelvis, always hidden in the rendered body, where the
    method's protocol has a marker on the greater trochanter. Each HIP marker moves laterally
    (along Y only, X and Z kept: the sagittal knee angle is unchanged) to where
    :func:`body_from_markers` puts a trochanter marker relative to its hip joint, TROCHANTER_LATERAL_M x (height /
    1.75 m) + the marker radius lateral of the joint centre (the near hip faces the camera, the far
    one is behind the pelvis as in every capture). ``markers_lab`` (T, 14, 3) gait-lab frame (X
    forward, Y left, Z up), m; NaN samples stay NaN. Returns a copy."""
    out = markers_lab.copy()
    sc = float(body.dims["height_m"]) / 1.75
    for s, lat_y in (("R", -1.0), ("L", 1.0)):
        j = MODEL_MARKERS.index(f"{s}_HIP")
        ok = np.isfinite(out[:, j, 1])
        out[ok, j, 1] = body.joints[f"{s}_hip"][ok, 1] + lat_y * (TROCHANTER_LATERAL_M * sc + marker_radius_m)
    return out


def body_from_markers(markers_lab: np.ndarray, rate_hz: float, marker_radius_m: float,
                      mirrored_left_leg: bool = True, hip_marker: str = "trochanter") -> Body:
    """Approximate body of a real capture from the 14 model markers (gait-lab frame: X forward,
    Y left, Z up). Missing markers are synthesised from the others with Winter (2009) proportions.
    ``mirrored_left_leg``: the left leg markers were moved medially (:func:`mirror_far_leg_markers`).
    ``hip_marker``: what the hip marker is ("trochanter", "asis" or "joint_centre"): the hip joint
    centres and the pelvis box are placed so that the marker sits on the body surface (ASIS taken
    ~5 cm anterior and ~8 cm above the joint centre, an approximation of Bell et al. 1990)."""
    M = {n: _fill_gaps(markers_lab[:, i]) for i, n in enumerate(MODEL_MARKERS)}
    T = markers_lab.shape[0]
    fwd = np.array([1.0, 0.0, 0.0])
    upv = np.array([0.0, 0.0, 1.0])
    R = marker_radius_m
    # Leg length from the mapped markers (hip marker to ankle), else a 1.75 m adult.
    legs = []
    for s in "RL":
        h, a = M[f"{s}_HIP"], M[f"{s}_ANK"]
        if np.isfinite(h).all() and np.isfinite(a).all():
            legs.append(np.nanmedian(h[:, 2] - a[:, 2]))
    height = float(np.clip((np.mean(legs) + 0.039 * 1.75) / 0.53, 1.2, 2.1)) if legs else 1.75
    sc = height / 1.75
    j: dict[str, np.ndarray] = {}
    for s in "RL":
        lat = np.array([0.0, -1.0 if s == "R" else 1.0, 0.0])
        leg = np.array([0.0, -1.0, 0.0]) if mirrored_left_leg else lat
        hipm = M[f"{s}_HIP"]
        ank = M[f"{s}_ANK"]
        kne = M[f"{s}_KNE"]
        hee, toe = M[f"{s}_HEE"], M[f"{s}_TOE"]
        if not np.isfinite(ank).all():
            ank = (hee + np.array([0.06, 0.0, 0.04]) * sc) if np.isfinite(hee).all() else toe - np.array([0.14, 0.0, -0.05]) * sc
        if not np.isfinite(hee).all():
            hee = ank - np.array([0.06, 0.0, 0.04]) * sc
        if not np.isfinite(toe).all():
            toe = ank + np.array([0.14, 0.0, -0.05]) * sc
        if not np.isfinite(hipm).all():
            other = M["L_HIP" if s == "R" else "R_HIP"]
            hipm = other + (lat * 0.2 * sc if np.isfinite(other).all() else ank + upv * 0.85 * sc)
        if not np.isfinite(kne).all():
            kne = 0.5 * (hipm + ank) + fwd * 0.04 * sc
        if hip_marker == "asis":
            j[f"{s}_hip"] = hipm - lat * (0.035 * sc + R) - fwd * 0.05 * sc - upv * 0.08 * sc
        elif hip_marker == "joint_centre":
            j[f"{s}_hip"] = hipm.copy()
        else:
            j[f"{s}_hip"] = hipm - lat * (TROCHANTER_LATERAL_M * sc + R)
        j[f"{s}_knee"] = kne - leg * (0.060 * sc + R)
        j[f"{s}_ankle"] = ank - leg * (0.047 * sc + R)
        j[f"{s}_heel"] = hee + fwd * (R + 0.04 * sc)
        j[f"{s}_toe"] = toe - leg * (0.04 * sc + R) + upv * 0.01
    pelvis = 0.5 * (j["R_hip"] + j["L_hip"])
    trunk = 0.29 * height
    sho = {s: M[f"{s}_SHO"] for s in "RL"}
    for s in "RL":
        lat = np.array([0.0, -1.0 if s == "R" else 1.0, 0.0])
        if np.isfinite(sho[s]).all():
            j[f"{s}_shoulder"] = sho[s] - lat * (0.01 * sc + R) - upv * 0.055 * sc
        else:
            j[f"{s}_shoulder"] = pelvis + upv * (trunk - 0.035 * sc) + lat * 0.1 * height
    neck = 0.5 * (j["R_shoulder"] + j["L_shoulder"]) + upv * 0.035 * sc
    j["pelvis"], j["neck"], j["head"] = pelvis, neck, neck + upv * 0.10 * height
    for s in "RL":
        lat = np.array([0.0, -1.0 if s == "R" else 1.0, 0.0])
        # Arm swing opposite to the ipsilateral leg: forward when the ankle is behind the pelvis.
        rel = (j[f"{s}_ankle"][:, 0] - pelvis[:, 0]) / (0.35 * sc)
        alpha = -np.radians(18.0) * np.clip(rel, -1.0, 1.0)
        elbow = np.radians(20.0)
        ua, fa, hd = 0.186 * height, 0.146 * height, 0.108 * height
        el = j[f"{s}_shoulder"] + np.stack([ua * np.sin(alpha), np.full(T, lat[1] * 0.035 * sc), -ua * np.cos(alpha)], 1)
        wr = el + np.stack([fa * np.sin(alpha + elbow), np.zeros(T), -fa * np.cos(alpha + elbow)], 1)
        j[f"{s}_elbow"], j[f"{s}_wrist"] = el, wr
        j[f"{s}_hand"] = wr + np.stack([hd * np.sin(alpha + elbow), np.zeros(T), -hd * np.cos(alpha + elbow)], 1)
    # Keep the hip markers outside the pelvis box: half width from the markers' own separation.
    sep = np.linalg.norm(M["R_HIP"] - M["L_HIP"], axis=1)
    sep_m = float(np.nanmedian(sep)) if np.isfinite(sep).any() else 0.191 * height
    pelvis_hw = float(min(0.5 * 0.191 * height - 0.005 * sc, 0.5 * sep_m - R - 0.004))
    if hip_marker == "joint_centre":
        pelvis_hw = 0.5 * 0.191 * height - 0.005 * sc
    # A slimmer shank than the generator's: real heel markers sit near the ankle joint's lateral
    # position and must not be swallowed by the shank's ankle cap when seen from the side.
    radii = {"thigh": 0.058 * sc, "shank": 0.036 * sc, "foot": 0.035 * sc, "upper_arm": 0.043 * sc,
             "forearm": 0.035 * sc, "hand": 0.028 * sc, "head": 0.10 * sc, "neck": 0.055 * sc,
             "pelvis_half_width": pelvis_hw, "trunk_half_depth": 0.06 * height,
             "chest_half_width": 0.1 * height - 0.035 * sc}
    return Body(j, radii, {"height_m": height, "estimated_from_markers": 1.0})
