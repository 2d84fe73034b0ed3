"""A small kinematic walker: the 14 model markers of steady straight gait with exact truth.

Used by tests, contract inputs and the ``kinegait demo`` fallback when the image stages are not
installed. Not a simulator of images (see ``kinegait.stages.source.simulated`` for that).

Model (sagittal plane, lab frame: +X walking direction, +Z up, Y lateral, metres): each foot
is a rigid triangle (heel, ankle, 5th metatarsal) whose pose is the heel position and a pitch.
Heel strike starts a loading response rotating about the heel (toe up -> flat), the foot stays
flat until heel rise, then rolls over the toe tip until toe off; in swing the heel moves to the
next flat-foot position along a minimum-jerk path cut off before rest (the heel still moves
when it lands, as in real gait) with a clearance bump. The hip moves forward at the mean
speed; the knee follows from two-link inverse kinematics (it flexes forward).

Toe off (``take_off="moving"``, the default): the foot leaves the ground *moving*, as real feet
do. The swing's minimum-jerk path starts at ``swing_take_off_phase`` (0.27), where the heel moves
at 62 % of its peak swing speed, and the heel rise accelerates (pitch ~ u^k, k chosen so the
heel's forward speed is continuous at toe off); the pitch keeps rising briefly into the swing so
the toe marker's speed is continuous too. Reference: on the realgait trials at their native
rates, the heel moves at a median 2.4 m/s (62 % of the range between its 25th and 95th speed
percentiles) and the toe marker at 1.2 m/s (27 %) at the force-plate toe off
(benchmarks/accuracy.py, ``walker_take_off``). ``take_off="rest"`` is version 1 of this
walker: the heel rise ends at rest and the swing starts at 8 % of its path, so at toe off the
heel and toe move at only ~5 % of their speed range - a toe take-off no real foot shows, which
made every kinematic detector ~30-40 ms late on generated gait.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from kinegait.stages.common.sagittal import MODEL_LABELS

from kinegait.artifacts import GaitEvent, Markers


@dataclass(frozen=True)
class WalkerParams:
    stride_time_s: float = 1.1
    stride_length_m: float = 1.3
    stance_frac: tuple[float, float] = (0.6, 0.6)  # L, R
    step_ratio_l: float = 0.5  # fraction of the stride covered by the step onto the left foot
    thigh_m: float = 0.47
    shank_m: float = 0.46
    hip_height_m: float = 0.91
    foot_length_m: float = 0.20
    ankle_in_foot_m: tuple[float, float] = (0.05, 0.07)  # ankle from heel: forward, up
    hs_pitch_deg: float = 15.0  # toe-up angle at heel strike
    to_pitch_deg: float = 50.0  # heel-up angle at toe off (version 1: 35)
    clearance_m: float = 0.06
    take_off: str = "moving"  # "moving" (real feet) or "rest" (version 1), see the module doc
    swing_take_off_phase: float = 0.27  # minimum-jerk phase at which the swing starts ("moving")
    rate_hz: float = 100.0
    duration_s: float = 4.0
    start_phase_s: float = 0.3  # time of the first right heel strike
    noise_m: float = 0.0
    seed: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


def _mj(u: np.ndarray) -> np.ndarray:
    return 10 * u**3 - 15 * u**4 + 6 * u**5


def _foot(t: np.ndarray, p: WalkerParams, side: int, t_hs0: float, x0: float) -> dict[str, np.ndarray]:
    """Heel, ankle, toe (h, v) arrays and event times for one foot (side 0 = L, 1 = R)."""
    T, S = p.stride_time_s, p.stride_length_m
    st = p.stance_frac[side] * T
    L = p.foot_length_m
    ah, av = p.ankle_in_foot_m
    lr = 0.1 * T
    heel_off = st - 0.25 * T if st - 0.25 * T > lr else 0.6 * st
    n = t.size
    heel = np.zeros((n, 2))
    pitch = np.zeros(n)
    hs_pitch, to_pitch = np.radians(p.hs_pitch_deg), np.radians(p.to_pitch_deg)
    moving = p.take_off == "moving"
    if p.take_off not in ("moving", "rest"):
        raise ValueError(f"WalkerParams.take_off is {p.take_off!r}; expected 'moving' or 'rest'")
    c0, c1 = (p.swing_take_off_phase if moving else 0.08), 0.88  # neither take-off nor landing happens at rest
    m0, m1 = _mj(np.array(c0)), _mj(np.array(c1))
    lp = L + 0.06  # the foot rolls over the toe tip, ahead of the metatarsal marker
    k_rise = 2.0  # exponent of the heel-rise pitch profile (pitch ~ u^k)
    pitch_rate_to = 0.0  # pitch rate at toe off, rad/s
    if moving:
        # heel forward speed at the swing's start; the heel rise must end with the same speed
        dx = S - lp * (1 - np.cos(to_pitch))
        v0 = dx * 30 * c0**2 * (1 - c0) ** 2 * (c1 - c0) / float(m1 - m0) / (T - st)
        pitch_rate_to = v0 / (lp * np.sin(to_pitch))
        k_rise = max(2.0, pitch_rate_to * (st - heel_off) / to_pitch)
    k_first = int(np.floor((t[0] - t_hs0) / T)) - 1
    k_last = int(np.ceil((t[-1] - t_hs0) / T)) + 1
    hs_times, to_times = [], []
    for k in range(k_first, k_last + 1):
        ths = t_hs0 + k * T
        xk = x0 + k * S
        tto = ths + st
        hs_times.append(ths)
        to_times.append(tto)
        # stance: loading response about the heel, flat, heel rise about the toe
        sel = (t >= ths) & (t < tto)
        tau = t[sel] - ths
        pc = np.where(tau < lr, -hs_pitch * (1 - _mj(np.clip(tau / lr, 0, 1))), 0.0)
        rise = tau >= heel_off
        ur = np.clip((tau - heel_off) / (st - heel_off), 0, 1)
        pc = np.where(rise, to_pitch * (ur**k_rise if moving else _mj(ur)), pc)
        hh = np.full(tau.size, xk)
        hv = np.zeros(tau.size)
        # rolling over the toe tip, ahead of the metatarsal marker: that marker moves before toe off
        hh = np.where(rise, xk + lp - lp * np.cos(pc), hh)
        hv = np.where(rise, lp * np.sin(pc), hv)
        heel[sel] = np.stack([hh, hv], -1)
        pitch[sel] = pc
        # swing to the next flat position
        t_next = t_hs0 + (k + 1) * T  # the next stance's start, computed the same way (no sample left out)
        sel = (t >= tto) & (t < t_next)
        u = (t[sel] - tto) / (t_next - tto)
        start = np.array([xk + lp * (1 - np.cos(to_pitch)), lp * np.sin(to_pitch)])
        end = np.array([xk + S, 0.0])
        prog = (_mj(c0 + u * (c1 - c0)) - m0) / (m1 - m0)
        hh = start[0] + (end[0] - start[0]) * prog
        hv = start[1] * (1 - u) ** 2 + p.clearance_m * np.sin(np.pi * u) ** 1.5
        heel[sel] = np.stack([hh, hv], -1)
        pc = to_pitch + (-hs_pitch - to_pitch) * _mj(np.clip(u * 1.15, 0, 1))
        if moving:
            # the pitch keeps rising briefly after toe off (continuous pitch rate, decays within ~10 %)
            pc = pc + pitch_rate_to * (t_next - tto) * u * (1 - u) ** 10
        pitch[sel] = pc
    c, s = np.cos(pitch), np.sin(pitch)
    toe = heel + L * np.stack([c, -s], -1)
    ankle = heel + np.stack([ah * c + av * s, -ah * s + av * c], -1)
    lift = 0.02 * np.stack([s, c], -1)  # marker centres 2 cm above the sole, fixed in the foot
    heel = heel + lift
    toe = toe + lift
    return {"heel": heel, "ankle": ankle, "toe": toe, "hs": np.array(hs_times), "to": np.array(to_times)}


def _knee(hip: np.ndarray, ankle: np.ndarray, a: float, b: float) -> tuple[np.ndarray, np.ndarray]:
    d_vec = ankle - hip
    d = np.linalg.norm(d_vec, axis=-1)
    d = np.minimum(d, a + b - 1e-9)
    u = d_vec / np.linalg.norm(d_vec, axis=-1, keepdims=True)
    cos_a = np.clip((a**2 + d**2 - b**2) / (2 * a * d), -1, 1)
    alpha = np.arccos(cos_a)
    rot = np.stack([u[:, 0] * np.cos(alpha) - u[:, 1] * np.sin(alpha),
                    u[:, 0] * np.sin(alpha) + u[:, 1] * np.cos(alpha)], -1)
    knee = hip + a * rot
    cos_g = np.clip((a**2 + b**2 - d**2) / (2 * a * b), -1, 1)
    return knee, 180.0 - np.degrees(np.arccos(cos_g))


def walk(p: WalkerParams = WalkerParams()) -> dict[str, Any]:
    """Marker positions (T, 14, 3) in the lab frame, time_s, and truth (events, steps, strides, knee)."""
    t = np.arange(round(p.duration_s * p.rate_hz)) / p.rate_hz
    T, S = p.stride_time_s, p.stride_length_m
    v = S / T
    t_r = p.start_phase_s
    t_l = t_r + 0.5 * T
    x_r0 = 0.0
    x_l0 = x_r0 + p.step_ratio_l * S
    feet = {1: _foot(t, p, 1, t_r, x_r0), 0: _foot(t, p, 0, t_l, x_l0)}
    # pelvis above the right ankle at right mid-stance
    c = x_r0 + p.ankle_in_foot_m[0] - v * (t_r + 0.3 * T)
    hip = np.stack([v * t + c, p.hip_height_m + 0.015 * np.cos(4 * np.pi * (t - t_r) / T)], -1)
    pos = np.full((t.size, len(MODEL_LABELS), 3), np.nan)
    knee_deg = np.zeros((t.size, 2))
    lat = {1: -0.12, 0: 0.12}
    for side, prefix in ((1, "R"), (0, "L")):
        f = feet[side]
        knee, kd = _knee(hip, f["ankle"], p.thigh_m, p.shank_m)
        knee_deg[:, side] = kd
        fem = hip + 0.5 * (knee - hip)
        sho = hip + np.array([0.03, 0.5])
        for name, hv in (("SHO", sho), ("HIP", hip), ("FEM", fem), ("KNE", knee), ("ANK", f["ankle"]),
                         ("HEE", f["heel"]), ("TOE", f["toe"])):
            j = MODEL_LABELS.index(f"{prefix}_{name}")
            pos[:, j, 0] = hv[:, 0]
            pos[:, j, 1] = lat[side]
            pos[:, j, 2] = hv[:, 1]
    if p.noise_m > 0:
        pos = pos + np.random.default_rng(p.seed).normal(0, p.noise_m, pos.shape)
    t_end = float(t[-1])
    events: list[dict[str, Any]] = []
    for side, sname in ((1, "R"), (0, "L")):
        for kind, key in (("heel_strike", "hs"), ("toe_off", "to")):
            events += [{"side": sname, "kind": kind, "time_s": float(x)} for x in feet[side][key] if 0 <= x <= t_end]
    events.sort(key=lambda e: e["time_s"])
    strides: list[dict[str, Any]] = []
    steps: list[dict[str, Any]] = []
    for side, sname in ((1, "R"), (0, "L")):
        hs, _to = feet[side]["hs"], feet[side]["to"]
        st = p.stance_frac[side] * T
        for a in hs:
            if a >= 0 and a + T <= t_end:
                strides.append({"side": sname, "start_s": float(a), "end_s": float(a + T), "length_m": S,
                                "duration_s": T, "stance_s": st, "swing_s": T - st,
                                "stance_pct": 100 * st / T, "swing_pct": 100 * (T - st) / T})
    all_hs = sorted((float(x), s) for s, f in (("R", feet[1]), ("L", feet[0])) for x in f["hs"] if 0 <= x <= t_end)
    for (ta, _sa), (tb, sb) in itertools.pairwise(all_hs):
        length = p.step_ratio_l * S if sb == "L" else (1 - p.step_ratio_l) * S
        steps.append({"side": sb, "start_s": ta, "end_s": tb, "length_m": length})
    strides.sort(key=lambda s: s["start_s"])
    return {"time_s": t, "position_m": pos, "events": events, "steps": steps, "strides": strides,
            "knee_angle_deg": knee_deg}


def walker_markers(duration_s: float = 4.0, **kw: Any) -> tuple[Markers, list[GaitEvent]]:
    """Markers (lab frame, +Z up, +X forward) and truth events of a walker trial."""
    w = walk(WalkerParams(duration_s=duration_s, **kw))
    n = w["time_s"].size
    m = Markers(labels=list(MODEL_LABELS), time_s=w["time_s"], position_m=w["position_m"],
                centroid_px=np.full((n, len(MODEL_LABELS), 2), np.nan, np.float32),
                confidence=np.ones((n, len(MODEL_LABELS)), np.float32),
                filled=np.zeros((n, len(MODEL_LABELS)), bool), valid=np.ones(n, bool),
                frame="lab", vertical_axis="+Z", progression_axis="+X")
    return m, [GaitEvent(**e) for e in w["events"]]


def to_camera(position_lab_m: np.ndarray, camera_distance_m: float = 3.0, camera_height_m: float = 0.9,
              direction: int = 1) -> np.ndarray:
    """Lab positions -> camera frame (X right, Y down, Z forward) of a camera on the subject's right.

    ``direction`` +1 walks towards camera +X, -1 towards -X.
    """
    p = np.asarray(position_lab_m)
    out = np.empty_like(p)
    out[..., 0] = direction * (p[..., 0] - np.nanmean(p[..., 0]))
    out[..., 1] = camera_height_m - p[..., 2]
    out[..., 2] = camera_distance_m + p[..., 1]
    return out
