"""Parametric gait generator: planted feet, rolling foot rockers, knee by inverse kinematics.

Lab frame of the generated motion: metres, X = walking direction, Y = the subject's left,
Z = up, origin on the floor on the line of progression. Time in seconds.

Construction (deterministic for a seed):

1. **Timeline.** Strides alternate R, L heel strikes. Each stride time is ``T (1 + cv e)``, e ~ N(0, 1)
   (stride-time CV of healthy adults 1-3 %: Hausdorff 2005, J NeuroEng Rehabil 2:19; higher after
   stroke: Balasubramanian et al. 2009, Arch Phys Med Rehabil 90:1419). A stride is split into
   double support / single support by each side's stance fraction (healthy ~ 60-62 %, Perry &
   Burnfield 2010, Gait Analysis, ch. 1). Hemiparetic gait: longer stance on the unaffected side
   (about 70 % vs 60-65 %; Olney & Richards 1996, Gait Posture 4:136).
2. **Footprints.** Heel-strike positions advance by step lengths; the step with the affected foot
   leading is a fraction ``step_ratio`` of the stride (paretic step usually longer; Patterson et al.
   2010, Neurorehabil Neural Repair 24:1280). Step lengths vary with the stride time.
3. **Stance foot.** The four rockers of Perry & Burnfield (2010, ch. 4): heel rocker (rotation about
   the heel contact from the heel-strike pitch to flat), foot flat (ankle rocker), forefoot rocker
   about the metatarsal heads from heel rise, then, from 50 % of the cycle (81 % of stance) to toe
   off, the toe rocker: the toes stay on the floor and the MT heads rise about the toe tip by the
   toe pitch ``toe_rocker`` while the foot pitches on to ``to_pitch``, so the toe tip is the last
   contact. The planted contact point (heel, MT heads, toe tip) does not slide (until the toe
   roll-off below, in the last 7 % of stance). Until simulator 3
   there was no toe rocker: at toe off the heel stood 165 mm above its stance minimum and rose at
   ~0.85 m/s, against 203 mm and 1.16 m/s at the force-plate toe offs of the realgait trials
   (benchmarks/generator_fidelity.py). The foot leaves the floor moving forward: in pre-swing
   (50-62 % of the cycle) the limb is unloaded onto the other foot while the knee flexes to ~40
   deg and the ankle plantar-flexes (Perry & Burnfield 2010, pre-swing in the ankle-foot and knee
   chapters), so the foot's pitch rate peaks at toe off (pitch ~ u ** 2.2 from heel rise, was
   u ** 1.6; toe pitch ~ u ** 2.5, was u ** 3, which keeps the heel's rise rate near the real
   one) and over the last 7 % of stance the unloaded toe contact rolls forward (toe roll-off),
   reaching ``toe_roll`` x walking speed at toe off (healthy 0.78 m/s, ~12 mm of roll; until then
   the heel, MT heads, toe tip stay planted). The targets are the realgait force-plate toe offs
   (heel and toe marker trajectories as in Winter 1992, Phys Ther 72:45, and Winter 2009): heel
   forward 2.45 m/s (IQR 2.07-2.60), toe marker 1.19 m/s (0.80-1.40). Simulator 3 kept the toe tip
   planted to toe off: 1.36 and 0.56 m/s, so the gradient detector (its toe-off threshold is
   calibrated on those trials) found toe off ~22 ms late on generated gait.
4. **Pelvis.** Forward position: monotone (PCHIP) through the heel-strike instants; height: the
   highest position that keeps each stance knee at or above its target stance flexion (loading
   response peak at ~15 % of stance), smoothed; this gives the ~4-5 cm vertical excursion of the
   compass gait. Small mediolateral sway towards the stance foot.
5. **Swing foot.** Horizontal ankle path: cubic Hermite between toe off and heel strike with the
   stance end velocity; height from a target knee-flexion curve (peak ``knee_swing_deg`` at ~35 % of
   swing; healthy ~60 deg, Perry & Burnfield; stiff-knee < 40 deg, Goldberg et al. 2004 J Biomech
   37:1189); if the foot would touch the floor, the swing-side hip hikes (pelvic obliquity), a
   compensation of stiff-knee and hemiparetic gait (Kerrigan et al. 2000, Am J Phys Med Rehabil 79:247).
6. **Knee** by two-link inverse kinematics (thigh, shank) in the plane of hip and ankle, pointing
   forward. Knee flexion truth (0 = straight) from the hip joint centre, knee and ankle.
7. **Arms** swing opposite to the ipsilateral leg (~ +-20 deg healthy; reduced on the affected side).

Segment lengths default to Winter's fractions of body height (Winter 2009, Biomechanics and Motor
Control of Human Movement, 4th ed., Fig. 4.1, after Drillis & Contini 1966).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from kinegait.stages.common.mocap_io import MODEL_MARKERS, Motion
from scipy.interpolate import PchipInterpolator
from scipy.ndimage import gaussian_filter1d, maximum_filter1d, minimum_filter1d

Pattern = Literal["healthy", "hemiparetic", "stiff-knee", "slow"]
PATTERNS: tuple[str, ...] = ("healthy", "hemiparetic", "stiff-knee", "slow")

#: Internal sampling rate of the generated motion (the renderer interpolates at frame times), Hz.
GEN_RATE_HZ = 500.0


@dataclass(frozen=True)
class Anthropometry:
    """Body dimensions, m. Defaults: Winter (2009) Fig. 4.1 fractions of height H."""

    height_m: float = 1.75
    thigh_m: float | None = None  # hip joint centre to knee, 0.245 H
    shank_m: float | None = None  # knee to ankle, 0.246 H
    ankle_height_m: float | None = None  # 0.039 H
    foot_length_m: float | None = None  # 0.152 H
    hip_separation_m: float | None = None  # between hip joint centres, ~0.1 H
    pelvis_width_m: float | None = None  # bitrochanteric, 0.191 H
    shoulder_width_m: float | None = None  # 0.259 H (between shoulder joint centres ~0.2 H)
    upper_arm_m: float | None = None  # 0.186 H
    forearm_m: float | None = None  # 0.146 H
    hand_m: float | None = None  # 0.108 H
    trunk_depth_m: float | None = None  # antero-posterior chest depth ~0.12 H

    def resolved(self) -> Anthropometry:
        H = self.height_m
        d = {"thigh_m": 0.245, "shank_m": 0.246, "ankle_height_m": 0.039, "foot_length_m": 0.152,
             "hip_separation_m": 0.100, "pelvis_width_m": 0.191, "shoulder_width_m": 0.200,
             "upper_arm_m": 0.186, "forearm_m": 0.146, "hand_m": 0.108, "trunk_depth_m": 0.12}
        return replace(self, **{k: (getattr(self, k) if getattr(self, k) is not None else f * H) for k, f in d.items()})

    @property
    def scale(self) -> float:
        return self.height_m / 1.75

    def as_dict(self) -> dict[str, float]:
        r = self.resolved()
        out = {k: float(getattr(r, k)) for k in r.__dataclass_fields__}
        out["hip_height_m"] = float(r.ankle_height_m + r.thigh_m + r.shank_m)  # type: ignore[operator]
        out["shoulder_height_m"] = 0.818 * r.height_m
        return out


@dataclass(frozen=True)
class GaitParams:
    """Gait pattern parameters. ``None`` fields take the pattern's default (:data:`PATTERN_DEFAULTS`)."""

    pattern: Pattern = "healthy"
    speed_m_s: float | None = None
    cadence_steps_min: float | None = None
    stride_time_cv: float | None = None
    step_length_cv: float | None = None
    affected_side: Literal["L", "R"] = "R"
    n_strides: int = 4
    step_width_m: float = 0.10
    knee_swing_deg: float | None = None  # affected side (or both for healthy/slow)
    knee_swing_unaffected_deg: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)


#: Pattern defaults. a_ = affected side, u_ = unaffected side (the same for symmetric patterns).
#: Sources: healthy speed/cadence/stance: Perry & Burnfield 2010; Bohannon 1997 (Age Ageing 26:15)
#: comfortable speed ~1.3-1.4 m/s. Hemiparetic: Olney & Richards 1996 (speed 0.2-0.8 m/s, cadence
#: 60-90 steps/min, paretic knee peak swing flexion ~ 35-40 deg). Slow cautious gait: Herman et al.
#: 2005 (Gait Posture 21:178): reduced speed and stride, longer double support.
#: ``to_pitch``: foot (heel - MT heads) pitch at toe off, deg; ``toe_rocker``: toe segment pitch at toe
#: off (the MT heads' rise about the toe tip, Perry & Burnfield's toe rocker), deg. Healthy 30 deg puts
#: the heel at toe off at the real trials' median height (benchmarks/generator_fidelity.py); the
#: other patterns scale it by their ``to_pitch`` reduction relative to healthy (reduced push-off; no
#: real pathological data here), the paretic / stiff side further (10 and 6 deg): the rising ankle
#: flexes the knee, and 16 deg put the stiff knee's peak at 35 deg (target 22).
#: ``toe_roll``: forward speed of the toe contact at toe off (the toe roll-off, module doc point 3)
#: as a fraction of the walking speed. Healthy 0.60 (0.78 m/s at 1.3 m/s) puts the heel's and the toe
#: marker's forward velocities at toe off inside the real force-plate trials' IQR (simulator 4); the
#: other patterns scale it by their ``to_pitch`` reduction, like ``toe_rocker`` (weaker push-off).
PATTERN_DEFAULTS: dict[str, dict[str, float]] = {
    "healthy": dict(speed=1.30, cadence=110.0, cv=0.018, step_cv=0.02, a_stance=0.61, u_stance=0.61,
                    step_ratio=0.50, a_knee=60.0, u_knee=60.0, a_lr=16.0, u_lr=16.0, a_hs_pitch=20.0,
                    u_hs_pitch=20.0, a_to_pitch=55.0, u_to_pitch=55.0, a_arm=20.0, u_arm=20.0, a_elbow=20.0,
                    a_toe_rocker=30.0, u_toe_rocker=30.0, a_toe_roll=0.60, u_toe_roll=0.60, u_elbow=20.0, lean=3.0, clearance=0.015),
    "hemiparetic": dict(speed=0.60, cadence=84.0, cv=0.03, step_cv=0.04, a_stance=0.63, u_stance=0.71,
                        step_ratio=0.57, a_knee=38.0, u_knee=55.0, a_lr=6.0, u_lr=12.0, a_hs_pitch=4.0,
                        u_hs_pitch=15.0, a_to_pitch=30.0, u_to_pitch=45.0, a_arm=4.0, u_arm=14.0, a_elbow=70.0,
                        a_toe_rocker=10.0, u_toe_rocker=25.0, a_toe_roll=0.33, u_toe_roll=0.49, u_elbow=20.0, lean=6.0, clearance=0.010),
    "stiff-knee": dict(speed=0.90, cadence=96.0, cv=0.025, step_cv=0.03, a_stance=0.62, u_stance=0.65,
                       step_ratio=0.52, a_knee=22.0, u_knee=58.0, a_lr=4.0, u_lr=14.0, a_hs_pitch=8.0,
                       u_hs_pitch=18.0, a_to_pitch=30.0, u_to_pitch=50.0, a_arm=12.0, u_arm=18.0, a_elbow=25.0,
                       a_toe_rocker=6.0, u_toe_rocker=27.0, a_toe_roll=0.33, u_toe_roll=0.55, u_elbow=20.0, lean=4.0, clearance=0.012),
    "slow": dict(speed=0.75, cadence=92.0, cv=0.025, step_cv=0.03, a_stance=0.66, u_stance=0.66,
                 step_ratio=0.50, a_knee=52.0, u_knee=52.0, a_lr=10.0, u_lr=10.0, a_hs_pitch=12.0,
                 u_hs_pitch=12.0, a_to_pitch=40.0, u_to_pitch=40.0, a_arm=10.0, u_arm=10.0, a_elbow=25.0,
                 a_toe_rocker=22.0, u_toe_rocker=22.0, a_toe_roll=0.44, u_toe_roll=0.44, u_elbow=25.0, lean=7.0, clearance=0.015),
}

# Marker offsets from the skeleton, as fractions of height (lateral = away from the midline).
_MARKER_R_M = 0.0125  # default 25 mm marker; the simulator passes the configured radius


@dataclass
class Body:
    """Skeleton and body dimensions over time, lab frame (X forward, Y left, Z up), m.

    ``joints[name]`` is (T, 3): pelvis, neck, head, and per side (prefix R_/L_): hip (joint centre),
    knee, ankle, heel (posterior heel point), toe (toe tip), shoulder, elbow, wrist, hand (fingertips).
    ``radii`` in m. ``foot_pitch`` is not needed by the renderer (the foot capsule runs heel -> toe).
    """

    joints: dict[str, np.ndarray]
    radii: dict[str, float]
    dims: dict[str, float]


@dataclass
class GeneratedGait:
    """Output of :func:`generate_gait`: a Motion of the 14 model markers plus body and exact truth."""

    motion: Motion
    body: Body
    knee_angle_deg: np.ndarray  # (T, 2) columns L, R (hip joint centre - knee - ankle)
    events: list[dict[str, Any]]
    steps: list[dict[str, Any]]
    strides: list[dict[str, Any]]
    params: dict[str, Any]


# ------------------------------------------------------------------------------------ helpers
#: Neck (base of the head) and head-sphere radius as fractions of stature: shoulder level 0.818 H
#: (Winter 2009 Fig. 4.1), head radius 0.10 m at 1.75 m (the renderer's ``radii["head"]``).
NECK_FRACTION = 0.818
HEAD_RADIUS_FRACTION = 0.10 / 1.75


def head_above_neck_m(height_m: float) -> float:
    """Distance from the neck joint to the head sphere's centre, m, such that the top of the
    rendered head of an upright subject is at ``height_m`` (Winter's vertex, 1.000 H).

    Until simulator 2 the centre was 0.10 H above the neck, which put the rendered head top at
    0.975 H: 4.3 cm below the ``height_m`` written as truth for a 1.73 m subject, so a stature
    measured from the depth surface (``kinegait subject measure``) looked 6 cm low."""
    return (1.0 - NECK_FRACTION - HEAD_RADIUS_FRACTION) * float(height_m)


def _smoothstep(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def _hermite(s: np.ndarray, p0: float, p1: float, m0: float, m1: float) -> np.ndarray:
    """Cubic Hermite on s in [0, 1] with end slopes m0, m1 (per unit s)."""
    s2, s3 = s * s, s * s * s
    return (2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * m0 + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * m1


def _hip_height_for_knee(ankle: np.ndarray, hip_xy: np.ndarray, L1: float, L2: float, theta: np.ndarray) -> np.ndarray:
    """Hip height at which the knee flexes by ``theta`` (rad) with the ankle at ``ankle`` (.., 3)."""
    d2 = L1 * L1 + L2 * L2 + 2 * L1 * L2 * np.cos(theta)
    h2 = (hip_xy[..., 0] - ankle[..., 0]) ** 2 + (hip_xy[..., 1] - ankle[..., 1]) ** 2
    return ankle[..., 2] + np.sqrt(np.maximum(d2 - h2, 1e-6))


def two_link_knee(hip: np.ndarray, ankle: np.ndarray, L1: float, L2: float,
                  forward: np.ndarray = np.array([1.0, 0.0, 0.0])) -> tuple[np.ndarray, np.ndarray]:
    """Knee positions (T, 3) and flexion (T,) rad of a thigh L1 / shank L2 chain, knee pointing ``forward``."""
    v = ankle - hip
    d = np.linalg.norm(v, axis=-1)
    d = np.clip(d, abs(L1 - L2) + 1e-6, L1 + L2 - 1e-9)
    u = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)
    a = (L1 * L1 - L2 * L2 + d * d) / (2 * d)
    h = np.sqrt(np.maximum(L1 * L1 - a * a, 0.0))
    w = forward - np.sum(forward * u, axis=-1, keepdims=True) * u
    w /= np.maximum(np.linalg.norm(w, axis=-1, keepdims=True), 1e-12)
    knee = hip + a[:, None] * u + h[:, None] * w
    cos_int = np.clip((L1 * L1 + L2 * L2 - d * d) / (2 * L1 * L2), -1.0, 1.0)
    return knee, np.pi - np.arccos(cos_int)


def knee_flexion_deg(hip: np.ndarray, knee: np.ndarray, ankle: np.ndarray) -> np.ndarray:
    """3-point knee flexion (deg, 0 = straight) of (T, 3) trajectories; NaN where any is NaN."""
    a = hip - knee
    b = ankle - knee
    cos = np.sum(a * b, axis=-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return 180.0 - np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


# ------------------------------------------------------------------------------------ generator
def generate_gait(params: GaitParams | None = None, anthro: Anthropometry | None = None, seed: int = 0,
                  marker_radius_m: float = _MARKER_R_M, start_x_m: float = 0.0) -> GeneratedGait:
    """Generate a walk with ``params.n_strides`` full right strides (and one fewer full left strides).

    Returns markers at :data:`GEN_RATE_HZ` with exact events and step/stride truth. Time 0 is the
    first sample, a quarter stride before the first right heel strike.
    """
    p = params or GaitParams()
    if p.pattern not in PATTERN_DEFAULTS:
        raise ValueError(f"unknown gait pattern {p.pattern!r}; expected one of {', '.join(PATTERNS)}")
    if p.n_strides < 1:
        raise ValueError(f"n_strides must be >= 1, got {p.n_strides}")
    A = (anthro or Anthropometry()).resolved()
    D = dict(PATTERN_DEFAULTS[p.pattern])
    D.update(p.extra)
    rng = np.random.default_rng(seed)
    sc = A.scale
    L1, L2 = float(A.thigh_m), float(A.shank_m)  # type: ignore[arg-type]
    ha = float(A.ankle_height_m)  # type: ignore[arg-type]
    FL = float(A.foot_length_m)  # type: ignore[arg-type]
    speed = (p.speed_m_s if p.speed_m_s is not None else D["speed"] * sc)
    cadence = p.cadence_steps_min if p.cadence_steps_min is not None else D["cadence"]
    T_mean = 120.0 / cadence
    stride_len = speed * T_mean
    cv = p.stride_time_cv if p.stride_time_cv is not None else D["cv"]
    step_cv = p.step_length_cv if p.step_length_cv is not None else D["step_cv"]
    aff = p.affected_side
    symmetric = p.pattern in ("healthy", "slow")

    def side_par(side: str, key: str) -> float:
        if key == "knee":
            if side == aff and p.knee_swing_deg is not None:
                return p.knee_swing_deg
            if side != aff and p.knee_swing_unaffected_deg is not None:
                return p.knee_swing_unaffected_deg
            if symmetric and p.knee_swing_deg is not None:
                return p.knee_swing_deg
        return D[("a_" if side == aff else "u_") + key]

    # Foot geometry in the foot frame (x forward, z up), origin at the heel contact point, foot flat.
    heel_back = 0.0
    ankle_fx = 0.20 * FL          # ankle joint ahead of the heel contact
    mt_fx = 0.72 * FL             # metatarsal heads (forefoot rocker pivot, MT5 marker)
    toe_len = FL - mt_fx          # MT heads to the toe tip (toe rocker radius)
    # Toe rocker from 50 % of the gait cycle to toe off at 62 % (Perry & Burnfield 2010, ch. 4).
    q_toe = 0.81
    # Toe roll-off over the last 7 % of stance (~45 ms of healthy gait), late in pre-swing, when
    # the limb is unloaded (Perry & Burnfield 2010, ch. 4); see the module doc, point 3.
    q_roll = 0.93
    # Exponent of the foot's pitch from heel rise to toe off (phi ~ u ** pitch_exp): 2.2 makes the
    # pitch rate peak at toe off (the rapid plantar flexion of pre-swing); simulator 3 had 1.6.
    pitch_exp = 2.2
    # Exponent of the toe segment's pitch over the toe rocker (psi ~ u ** toe_exp; simulator 3: 3.0):
    # with the faster foot pitch, 3.0 lifted the heel at 1.45 m/s just before toe off (real 1.16).
    toe_exp = 2.5
    foot_pts = {  # x, z (foot frame); lateral offsets handled separately
        "ankle": (ankle_fx, ha), "heel": (heel_back + 0.035 * sc, 0.035 * sc), "toe": (mt_fx, 0.03 * sc),
        "heel_c": (0.0, 0.0), "mt_c": (mt_fx, 0.0),
        "HEE": (heel_back - 0.005 * sc - marker_radius_m, 0.035 * sc), "TOE": (mt_fx, 0.012 * sc + marker_radius_m),
    }

    # ---- 1. timeline: heel strikes R0, L0, R1, L1 ... with per-stride jitter
    # Two extra strides so that both feet have well-defined stance/swing inside the cropped window.
    n = p.n_strides + 2
    T = T_mean * (1.0 + cv * rng.standard_normal(n))
    stance = {s: np.clip(side_par(s, "stance") + 0.008 * rng.standard_normal(n), 0.5, 0.8) for s in "RL"}
    t0 = 0.5 * T_mean
    hs: dict[str, list[float]] = {"R": [], "L": []}
    to: dict[str, list[float]] = {"R": [], "L": []}
    t = t0
    for i in range(n):
        swing_R = (1 - stance["R"][i]) * T[i]
        swing_L = (1 - stance["L"][i]) * T[i]
        ds = max(T[i] - swing_R - swing_L, 0.04 * T[i])
        ds1 = ds * 0.5
        hs["R"].append(t)
        to["L"].append(t + ds1)
        hs["L"].append(t + ds1 + swing_L)
        to["R"].append(t + ds1 + swing_L + (ds - ds1))
        t = to["R"][-1] + swing_R  # next right heel strike
    t_end = t + 0.5 * T_mean
    rate = GEN_RATE_HZ
    tt = np.arange(0.0, t_end, 1.0 / rate)
    N = len(tt)

    # ---- 2. footprints: heel contact x at every HS
    ratio_a = D["step_ratio"]
    hs_x: dict[str, list[float]] = {"R": [], "L": []}
    x = start_x_m + 0.5 * stride_len
    order = sorted([(tv, s) for s in "RL" for tv in hs[s]])
    prev_t = None
    for tv, s in order:
        if prev_t is not None:
            # Step length scales with the step's duration share of the stride, plus noise.
            frac = ratio_a if s == aff else 1.0 - ratio_a
            x += stride_len * frac * (1.0 + step_cv * rng.standard_normal())
        hs_x[s].append(x)
        prev_t = tv
    foot_y = {s: (-1 if s == "R" else 1) * (0.5 * p.step_width_m * sc) for s in "RL"}
    foot_y = {s: foot_y[s] + 0.008 * sc * rng.standard_normal() for s in "RL"}

    # ---- 3. stance feet: pitch and pivot over time (NaN outside stance)
    ankle = {s: np.full((N, 3), np.nan) for s in "RL"}
    pitch = {s: np.full(N, np.nan) for s in "RL"}
    in_stance = {s: np.zeros(N, bool) for s in "RL"}
    lr_target = {s: np.full(N, np.nan) for s in "RL"}

    def pose_about(pivot_x: float, pivot_fx: float, phi: np.ndarray, pt: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        # Rotate the foot-frame point about the pivot (foot-frame x = pivot_fx, z = 0) by phi (toe up +).
        dx, dz = pt[0] - pivot_fx, pt[1]
        c, s_ = np.cos(phi), np.sin(phi)
        return pivot_x + dx * c - dz * s_, dx * s_ + dz * c

    stance_seg: dict[str, list[tuple[float, float, float]]] = {"R": [], "L": []}
    for s in "RL":
        phs = np.radians(side_par(s, "hs_pitch"))
        pto = np.radians(side_par(s, "to_pitch"))
        ptoe = np.radians(side_par(s, "toe_rocker"))
        v_roll = side_par(s, "toe_roll") * speed  # toe contact's forward speed at toe off, m/s
        lr = np.radians(side_par(s, "lr"))
        for k, t_hs in enumerate(hs[s]):
            later = [v for v in to[s] if v > t_hs]
            if not later:
                continue
            t_to = later[0]
            stance_seg[s].append((t_hs, t_to, hs_x[s][k]))
            m = (tt >= t_hs) & (tt <= t_to)
            q = (tt[m] - t_hs) / (t_to - t_hs)
            q_ff, q_ho = 0.18, 0.55
            phi = np.where(q < q_ff, phs * (1 - _smoothstep(q / q_ff)), 0.0)
            qq = np.clip((q - q_ho) / (1 - q_ho), 0, 1)
            phi = np.where(q > q_ho, -pto * qq ** pitch_exp, phi)
            hx = hs_x[s][k]
            ax_heel, az_heel = pose_about(hx, 0.0, phi, foot_pts["ankle"])
            ax_mt, az_mt = pose_about(hx + mt_fx, mt_fx, phi, foot_pts["ankle"])
            # Toe rocker: the toes stay on the floor and the MT heads rise about the toe tip, the
            # foot pitching on about them (psi = toe segment pitch, 0 until q_toe; zero rate there).
            psi = ptoe * np.clip((q - q_toe) / (1 - q_toe), 0, 1) ** toe_exp
            mtp_x = hx + FL - toe_len * np.cos(psi)
            mtp_z = toe_len * np.sin(psi)
            ax_mt = ax_mt - (hx + mt_fx) + mtp_x
            az_mt = az_mt + mtp_z
            # Toe roll-off: from q_roll the unloaded toe contact rolls forward, its speed rising
            # as u ** 2 (zero speed and acceleration at q_roll) to v_roll at toe off; the position
            # is that speed's integral over the stance time.
            u = np.clip((q - q_roll) / (1 - q_roll), 0, 1)
            ax_mt = ax_mt + v_roll * (t_to - t_hs) * (1 - q_roll) * u ** 3 / 3.0
            use_mt = q > q_ho
            ankle[s][m, 0] = np.where(use_mt, ax_mt, ax_heel)
            ankle[s][m, 2] = np.where(use_mt, az_mt, az_heel)
            ankle[s][m, 1] = foot_y[s]
            pitch[s][m] = phi
            in_stance[s][m] = True
            # Stance knee target: HS 3 deg -> loading-response peak at 15 % -> 5 deg at 45 %; free after.
            tgt = np.interp(q, [0.0, 0.15, 0.45, 0.6, 1.0], [np.radians(3), lr, np.radians(5), np.radians(5), np.radians(5)])
            tgt = np.where(q > 0.6, np.nan, tgt)
            lr_target[s][m] = tgt

    # ---- 4. pelvis: forward via PCHIP through (HS time, x), height by stance-knee constraints
    knots_t, knots_x = [], []
    for tv, s in order:
        other = "L" if s == "R" else "R"
        k = hs[s].index(tv)
        prev = [hs_x[other][j] for j, v in enumerate(hs[other]) if v < tv]
        trail = prev[-1] if prev else hs_x[s][k] - stride_len * 0.5
        knots_t.append(tv)
        knots_x.append(0.5 * (hs_x[s][k] + trail) + ankle_fx * 0.6)
    knots_t = [knots_t[0] - T_mean * 0.5, *knots_t, knots_t[-1] + T_mean * 0.5]
    knots_x = [knots_x[0] - stride_len * 0.25, *knots_x, knots_x[-1] + stride_len * 0.25]
    px = PchipInterpolator(knots_t, knots_x, extrapolate=True)(tt)
    # Sway towards the stance foot: +-1.5 cm at stride frequency (pelvis follows the loaded foot).
    py = np.zeros(N)
    for s in "RL":
        py += np.where(in_stance[s] & ~in_stance["L" if s == "R" else "R"], foot_y[s] * 0.3, 0.0)
    py = gaussian_filter1d(py, sigma=0.08 * rate)
    hip_off = {s: (-1 if s == "R" else 1) * 0.5 * float(A.hip_separation_m) for s in "RL"}  # type: ignore[arg-type]
    stand_h = ha + L1 + L2
    z_lim = np.full(N, stand_h - 0.005 * sc)
    z_hard = np.full(N, np.inf)
    for s in "RL":
        m = in_stance[s]
        hip_xy = np.stack([px, py + hip_off[s]], axis=1)
        tg = lr_target[s]
        mm = m & np.isfinite(tg)
        z_lim[mm] = np.minimum(z_lim[mm], _hip_height_for_knee(ankle[s][mm], hip_xy[mm], L1, L2, tg[mm]))
        z_hard[m] = np.minimum(z_hard[m], _hip_height_for_knee(ankle[s][m], hip_xy[m], L1, L2, np.full(m.sum(), np.radians(1.0))))
    # Erode then smooth (Gaussian truncated at the erosion half-width): smooth and never above
    # the reach limit, so the pelvis does not jump when a new stance constraint starts at heel strike.
    W = int(0.05 * rate)
    pz = minimum_filter1d(np.minimum(z_lim, z_hard), 2 * W + 1, mode="nearest")
    pz = gaussian_filter1d(pz, sigma=W / 3.0, mode="nearest", truncate=3.0)

    hip = {s: np.stack([px, py + hip_off[s], pz], axis=1) for s in "RL"}

    # ---- 5. swing feet
    for s in "RL":
        peak = np.radians(side_par(s, "knee"))
        clearance = D["clearance"] * sc
        segs = stance_seg[s]
        for j in range(len(segs) - 1):
            t_to, t_hs = segs[j][1], segs[j + 1][0]
            m = (tt > t_to) & (tt < t_hs)
            if not m.any():
                continue
            i0 = int(np.searchsorted(tt, t_to, side="right")) - 1
            i1 = int(np.searchsorted(tt, t_hs, side="left"))
            i0 = max(i0, 1)
            a0, a1 = ankle[s][i0], ankle[s][min(i1, N - 1)]
            # The path runs between the samples that hold a0 and a1 (the last stance sample before
            # toe off, the first at or after heel strike), not between the event times: a0 at t_to
            # held the foot still for up to a sample (a one-sample heel speed dip of up to 2 m/s).
            t_a, t_b = float(tt[i0]), float(tt[min(i1, N - 1)])
            dur = t_b - t_a
            v0 = (ankle[s][i0] - ankle[s][i0 - 1]) * rate * dur
            q = (tt[m] - t_a) / dur
            axp = _hermite(q, a0[0], a1[0], v0[0], 0.15 * (a1[0] - a0[0]))
            phi0, phi1 = pitch[s][i0], pitch[s][min(i1, N - 1)]
            dphi0 = (pitch[s][i0] - pitch[s][i0 - 1]) * rate * dur
            phi = _hermite(q, phi0, phi1, dphi0, 0.0)
            hipm = hip[s][m]
            _, th0 = two_link_knee(hip[s][i0:i0 + 1], a0[None], L1, L2)
            _, th1 = two_link_knee(hip[s][min(i1, N - 1):min(i1, N - 1) + 1], a1[None], L1, L2)
            sp = 0.35
            gam = np.log(0.5) / np.log(sp)
            base = th0[0] + (th1[0] - th0[0]) * _smoothstep(q)
            base_p = th0[0] + (th1[0] - th0[0]) * _smoothstep(np.array(sp))
            theta = base + max(peak - float(base_p), 0.0) * np.sin(np.pi * q ** gam) ** 2
            d = np.sqrt(L1 * L1 + L2 * L2 + 2 * L1 * L2 * np.cos(theta))
            ay = foot_y[s] + (a1[1] - a0[1]) * q
            dx = hipm[:, 0] - axp
            dy = hipm[:, 1] - ay
            dz = np.sqrt(np.maximum(d * d - dx * dx - dy * dy, 0.0))
            az = hipm[:, 2] - dz
            # The knee curve sets the height but not its rate at the ends: blend in the stance
            # ankle's vertical velocity at toe off and at the next heel strike (over ~10 % and ~5 %
            # of the swing), so that the ankle has no velocity jump at either event. The knee
            # curve's own rate is taken from the stance sample a0 / a1 to the first / last swing
            # sample (simulator 3: between the first two, which missed the curve's steep start).
            # The foot that leaves the floor moving forward (simulator 4) rises at ~1 m/s more than
            # the knee curve at toe off; blended over 5 % the heel's vertical velocity fell by
            # ~0.2 m/s within 4 ms of toe off.
            if az.size >= 4 and i1 + 1 < N:
                vz_to = (ankle[s][i0, 2] - ankle[s][i0 - 1, 2]) * rate
                vz_hs = (ankle[s][i1 + 1, 2] - ankle[s][i1, 2]) * rate
                d0 = vz_to - (az[0] - a0[2]) / (tt[m][0] - t_a)
                d1 = vz_hs - (a1[2] - az[-1]) / (t_b - tt[m][-1])
                tau_to, tau_hs = 0.10, 0.05
                az = az + dur * q * (1 - q) * (d0 * np.exp(-q / tau_to) - d1 * np.exp(-(1 - q) / tau_hs))
            # Lowest foot point (heel, toe tip, MT contact) relative to the ankle for this pitch.
            lows = []
            for key in ("mt_c", "heel_c"):
                ex, ez = foot_pts[key][0] - ankle_fx, foot_pts[key][1] - ha
                lows.append(ex * np.sin(phi) + ez * np.cos(phi))
            low_rel = np.min(np.stack(lows), axis=0)
            need = clearance * np.sin(np.pi * q) ** 0.5 - (az + low_rel)
            # Hip hiking (pelvic obliquity): raise the swing-side hip joint centre so that the foot
            # clears the floor without changing the knee angle (the stiff-knee compensation).
            W = int(0.03 * rate)
            lift = maximum_filter1d(np.maximum(need, 0.0), 2 * W + 1, mode="nearest")
            lift = gaussian_filter1d(lift, sigma=W / 3.0, mode="nearest", truncate=3.0)
            lift *= _smoothstep(q / 0.12) * _smoothstep((1.0 - q) / 0.12)
            hip[s][m, 2] += lift
            az = az + lift
            ankle[s][m] = np.stack([axp, ay, az], axis=1)
            pitch[s][m] = phi
        # before the first / after the last stance: hold the nearest valid pose, shifted with the pelvis
        bad = ~np.isfinite(ankle[s][:, 0])
        if bad.any():
            good = np.flatnonzero(~bad)
            idx = good[np.clip(np.searchsorted(good, np.arange(N)), 0, len(good) - 1)]
            shift = px - px[idx]
            ankle[s][bad] = ankle[s][idx[bad]] + np.stack([shift, np.zeros(N), np.zeros(N)], 1)[bad]
            pitch[s][bad] = pitch[s][idx[bad]]

    # ---- 6. knees and foot points
    joints: dict[str, np.ndarray] = {}
    knee_deg = np.zeros((N, 2))
    for col, s in ((0, "L"), (1, "R")):
        kn, _th = two_link_knee(hip[s], ankle[s], L1, L2)
        joints[f"{s}_hip"], joints[f"{s}_knee"], joints[f"{s}_ankle"] = hip[s], kn, ankle[s]
        knee_deg[:, col] = knee_flexion_deg(hip[s], kn, ankle[s])
        for key, name in (("heel", "heel"), ("toe", "toe"), ("HEE", "_HEE"), ("TOE", "_TOE")):
            ex, ez = foot_pts[key][0] - ankle_fx, foot_pts[key][1] - ha
            ph = pitch[s]
            pt = np.stack([ankle[s][:, 0] + ex * np.cos(ph) - ez * np.sin(ph), ankle[s][:, 1],
                           ankle[s][:, 2] + ex * np.sin(ph) + ez * np.cos(ph)], axis=1)
            joints[f"{s}_{name}" if not name.startswith("_") else f"{s}{name}"] = pt

    # ---- 7. trunk, head, arms
    lean = np.radians(D["lean"])
    trunk_len = 0.818 * A.height_m - stand_h
    pelvis = np.stack([px, py, pz], axis=1)
    up = np.array([np.sin(lean), 0.0, np.cos(lean)])
    neck = pelvis + trunk_len * up
    joints["pelvis"], joints["neck"] = pelvis, neck
    joints["head"] = neck + head_above_neck_m(A.height_m) * up
    # gait phase per side: 0 at own HS, piecewise linear
    for s in "RL":
        other = "L" if s == "R" else "R"
        ph = np.interp(tt, hs[other], np.arange(len(hs[other])), left=np.nan, right=np.nan)
        ph = np.nan_to_num(ph, nan=0.0)
        amp = np.radians(side_par(s, "arm"))
        # arm most forward when the contralateral heel strikes (phase 0 of the other side)
        alpha = amp * np.cos(2 * np.pi * ph) + np.radians(2.0)
        elbow = np.radians(side_par(s, "elbow")) + 0.4 * amp * (1 + np.cos(2 * np.pi * ph)) * 0.5
        sy = (-1 if s == "R" else 1) * 0.5 * float(A.shoulder_width_m)  # type: ignore[arg-type]
        sho = neck + np.array([0.0, sy, -0.02 * A.height_m])
        ua, fa, hd = float(A.upper_arm_m), float(A.forearm_m), float(A.hand_m)  # type: ignore[arg-type]
        # A slight abduction keeps the hanging arm outside the pelvis (arms hang lateral to the hips).
        abd = (-1 if s == "R" else 1) * 0.035 * sc
        el = sho + np.stack([ua * np.sin(alpha), np.full(N, abd), -ua * np.cos(alpha)], 1)
        wr = el + np.stack([fa * np.sin(alpha + elbow), np.full(N, abd * 0.5), -fa * np.cos(alpha + elbow)], 1)
        hn = wr + np.stack([hd * np.sin(alpha + elbow), np.zeros(N), -hd * np.cos(alpha + elbow)], 1)
        joints[f"{s}_shoulder"], joints[f"{s}_elbow"], joints[f"{s}_wrist"], joints[f"{s}_hand"] = sho, el, wr, hn

    radii = {"thigh": 0.058 * sc, "shank": 0.045 * sc, "foot": 0.035 * sc, "upper_arm": 0.043 * sc,
             "forearm": 0.035 * sc, "hand": 0.028 * sc, "head": 0.10 * sc, "neck": 0.055 * sc,
             "pelvis_half_width": 0.5 * float(A.pelvis_width_m) - 0.005 * sc,  # type: ignore[arg-type]
             "trunk_half_depth": 0.5 * float(A.trunk_depth_m),  # type: ignore[arg-type]
             "chest_half_width": 0.5 * float(A.shoulder_width_m) - 0.035 * sc}  # type: ignore[arg-type]

    # ---- markers (lab frame)
    mk = markers_from_joints(joints, radii, A, up, marker_radius_m)

    # ---- crop to the window where both feet are well defined; time 0 = window start
    w0 = hs["R"][1] - 0.25 * T_mean
    w1 = to["L"][n - 1] - 0.01
    keep = (tt >= w0) & (tt <= w1)
    shift_t = float(tt[keep][0])
    tt = tt[keep] - shift_t
    N = len(tt)
    mk = mk[keep]
    knee_deg = knee_deg[keep]
    joints = {k: v[keep] for k, v in joints.items()}
    hs = {sd: [v - shift_t for v in hs[sd]] for sd in "RL"}
    to = {sd: [v - shift_t for v in to[sd]] for sd in "RL"}
    t_last = float(tt[-1])
    order = sorted([(tv, sd) for sd in "RL" for tv in hs[sd] if 0.0 <= tv <= t_last])
    hs_x = {sd: [x for x, tv in zip(hs_x[sd], hs[sd], strict=True) if 0.0 <= tv <= t_last] for sd in "RL"}
    hs = {sd: [tv for tv in hs[sd] if 0.0 <= tv <= t_last] for sd in "RL"}
    to = {sd: [tv for tv in to[sd] if 0.0 <= tv <= t_last] for sd in "RL"}

    # ---- truth: events, steps, strides (times from t = 0 of the cropped motion)
    events: list[dict[str, Any]] = sorted(
        [{"side": s, "kind": "heel_strike", "time_s": float(v)} for s in "RL" for v in hs[s]]
        + [{"side": s, "kind": "toe_off", "time_s": float(v)} for s in "RL" for v in to[s]],
        key=lambda e: e["time_s"])
    steps = []
    for (ta, _sa), (tb, sb) in itertools.pairwise(order):
        # step length: A-P distance between the heels at this heel strike (the trailing heel may be lifted)
        trail_side = "L" if sb == "R" else "R"
        lead_x = np.interp(tb, tt, joints[f"{sb}_HEE"][:, 0])
        trail_x = np.interp(tb, tt, joints[f"{trail_side}_HEE"][:, 0])
        steps.append({"side": sb, "start_s": float(ta), "end_s": float(tb), "length_m": float(lead_x - trail_x)})
    strides: list[dict[str, Any]] = []
    for s in "RL":
        for k in range(len(hs[s]) - 1):
            a, b = hs[s][k], hs[s][k + 1]
            tos = [v for v in to[s] if a < v < b]
            if not tos:
                continue
            st = tos[0] - a
            dur = b - a
            strides.append({"side": s, "start_s": float(a), "end_s": float(b),
                            "length_m": float(hs_x[s][k + 1] - hs_x[s][k]), "duration_s": float(dur),
                            "stance_s": float(st), "swing_s": float(dur - st), "stance_pct": float(100 * st / dur),
                            "swing_pct": float(100 * (dur - st) / dur)})
    strides.sort(key=lambda d: d["start_s"])
    info = {"pattern": p.pattern, "seed": seed, "speed_m_s": float(speed), "cadence_steps_min": float(cadence),
            "stride_time_s": float(T_mean), "stride_length_m": float(stride_len), "stride_time_cv": float(cv),
            "affected_side": aff if not symmetric else None, "n_strides": p.n_strides}
    motion = Motion(list(MODEL_MARKERS), mk, rate, events, "+Z", "+X", (tt, knee_deg),
                    {"format": "generated", "generator": info, "anthropometry": A.as_dict()})
    body = Body(joints, radii, A.as_dict())
    return GeneratedGait(motion, body, knee_deg, events, steps, strides, info)


def generate_static(anthro: Anthropometry | None = None, duration_s: float = 3.0, seed: int = 0,
                    marker_radius_m: float = _MARKER_R_M, x_m: float = 0.0) -> GeneratedGait:
    """A static standing trial (subject modelling): upright stance facing +X at ``x_m``, feet
    under the hip joint centres, arms hanging, postural sway of a few mm at ~0.2-0.4 Hz
    (quiet-stance sway amplitude ~ 5 mm; Prieto et al. 1996, IEEE TBME 43:956)."""
    A = (anthro or Anthropometry()).resolved()
    rng = np.random.default_rng(seed)
    sc = A.scale
    L1, L2, ha, FL = float(A.thigh_m), float(A.shank_m), float(A.ankle_height_m), float(A.foot_length_m)  # type: ignore[arg-type]
    tt = np.arange(0.0, duration_s, 1.0 / GEN_RATE_HZ)
    N = len(tt)
    f1, f2 = 0.2 + 0.2 * rng.random(), 0.3 + 0.1 * rng.random()
    sway = np.stack([0.005 * np.sin(2 * np.pi * f1 * tt + rng.random() * 6), 0.003 * np.sin(2 * np.pi * f2 * tt + rng.random() * 6),
                     np.zeros(N)], 1)
    joints: dict[str, np.ndarray] = {}
    ankle_fx = 0.20 * FL
    for s in "RL":
        y = (-1 if s == "R" else 1) * 0.5 * float(A.hip_separation_m)  # type: ignore[arg-type]
        ank = np.tile([x_m, y, ha], (N, 1))
        hip = ank + np.array([0.0, 0.0, L1 + L2 - 0.0004]) + sway
        kn, _ = two_link_knee(hip, ank, L1, L2)
        joints[f"{s}_hip"], joints[f"{s}_knee"], joints[f"{s}_ankle"] = hip, kn, ank
        joints[f"{s}_heel"] = ank + np.array([-ankle_fx + 0.035 * sc, 0.0, 0.035 * sc - ha])
        joints[f"{s}_toe"] = ank + np.array([0.72 * FL - ankle_fx, 0.0, 0.03 * sc - ha])
        joints[f"{s}_HEE"] = ank + np.array([-ankle_fx - 0.005 * sc - marker_radius_m, 0.0, 0.035 * sc - ha])
        joints[f"{s}_TOE"] = ank + np.array([0.72 * FL - ankle_fx, 0.0, 0.012 * sc + marker_radius_m - ha])
    pelvis = 0.5 * (joints["R_hip"] + joints["L_hip"])
    trunk_len = 0.818 * A.height_m - (ha + L1 + L2)
    up = np.array([0.0, 0.0, 1.0])
    neck = pelvis + trunk_len * up
    joints["pelvis"], joints["neck"], joints["head"] = pelvis, neck, neck + head_above_neck_m(A.height_m) * up
    for s in "RL":
        sy = (-1 if s == "R" else 1) * 0.5 * float(A.shoulder_width_m)  # type: ignore[arg-type]
        abd = (-1 if s == "R" else 1) * 0.035 * sc
        sho = neck + np.array([0.0, sy, -0.02 * A.height_m])
        el = sho + np.array([0.0, abd, -float(A.upper_arm_m)])  # type: ignore[arg-type]
        wr = el + np.array([0.03 * sc, abd * 0.5, -float(A.forearm_m)])  # type: ignore[arg-type]
        joints[f"{s}_shoulder"], joints[f"{s}_elbow"], joints[f"{s}_wrist"] = sho, el, wr
        joints[f"{s}_hand"] = wr + np.array([0.01 * sc, 0.0, -float(A.hand_m)])  # type: ignore[arg-type]
    radii = {"thigh": 0.058 * sc, "shank": 0.045 * sc, "foot": 0.035 * sc, "upper_arm": 0.043 * sc,
             "forearm": 0.035 * sc, "hand": 0.028 * sc, "head": 0.10 * sc, "neck": 0.055 * sc,
             "pelvis_half_width": 0.5 * float(A.pelvis_width_m) - 0.005 * sc,  # type: ignore[arg-type]
             "trunk_half_depth": 0.5 * float(A.trunk_depth_m),  # type: ignore[arg-type]
             "chest_half_width": 0.5 * float(A.shoulder_width_m) - 0.035 * sc}  # type: ignore[arg-type]
    mk = markers_from_joints(joints, radii, A, up, marker_radius_m)
    knee = np.stack([knee_flexion_deg(joints[f"{s}_hip"], joints[f"{s}_knee"], joints[f"{s}_ankle"]) for s in "LR"], 1)
    info = {"pattern": "static", "seed": seed, "speed_m_s": 0.0, "n_strides": 0}
    motion = Motion(list(MODEL_MARKERS), mk, GEN_RATE_HZ, [], "+Z", "+X", (tt, knee),
                    {"format": "generated", "generator": info, "anthropometry": A.as_dict()})
    return GeneratedGait(motion, Body(joints, radii, A.as_dict()), knee, [], [], [], info)


def markers_from_joints(joints: dict[str, np.ndarray], radii: dict[str, float], A: Anthropometry,
                        up: np.ndarray, marker_radius_m: float) -> np.ndarray:
    """The 14 model marker centres (T, 14, 3) on the body surface around the skeleton.

    The camera is on the subject's right, so the leg markers sit on the surface facing it: lateral on
    the right leg, medial on the left leg (medial epicondyle, medial malleolus, 1st metatarsal head;
    the names keep the model's). Shoulder and hip markers are lateral on both sides (the left ones
    are hidden behind the trunk). Offsets (marker radius + segment half-width): greater trochanter at the pelvis width,
    mid-thigh on the thigh capsule, lateral epicondyle and malleolus just outside the thigh/shank
    capsules (~6 and ~4.7 cm from the joint centres at 1.75 m), heel on the posterior heel, 5th
    metatarsal head 4 cm lateral.
    """
    sc = A.scale
    R = marker_radius_m
    T = joints["pelvis"].shape[0]
    mk = np.full((T, len(MODEL_MARKERS), 3), np.nan)
    for s in "RL":
        lat = np.array([0.0, -1.0 if s == "R" else 1.0, 0.0])
        # Leg markers face the camera (on the subject's right): lateral on the right leg, medial on
        # the left leg, so that the far leg's markers are hidden only when the near leg passes.
        leg = np.array([0.0, -1.0, 0.0])
        hipj, kn, an = joints[f"{s}_hip"], joints[f"{s}_knee"], joints[f"{s}_ankle"]
        vals = {
            "SHO": joints[f"{s}_shoulder"] + (0.055 * sc) * up + lat * (0.01 * sc + R),
            "HIP": hipj + lat * (radii["pelvis_half_width"] - 0.5 * float(A.hip_separation_m) + 0.005 * sc + R)  # type: ignore[arg-type]
            + np.array([0.0, 0.0, -0.01 * sc]),
            "FEM": 0.5 * (hipj + kn) + leg * (radii["thigh"] + R),
            "KNE": kn + leg * (max(radii["thigh"], radii["shank"]) + 0.002 * sc + R),
            "ANK": an + leg * (radii["shank"] + 0.002 * sc + R),
            "HEE": joints[f"{s}_HEE"],
            "TOE": joints[f"{s}_TOE"] + leg * (0.04 * sc + R),
        }
        for key, v in vals.items():
            mk[:, MODEL_MARKERS.index(f"{s}_{key}")] = v
    return mk
