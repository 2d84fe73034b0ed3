"""The paper's gait-event method: global gradient filtering of the foot trajectories (Section II-D).

Reading of the method (the paper gives it in prose; these are the choices made here):

1. The heel's forward (horizontal) trajectory h(t), resampled to 100 frames/s, is a staircase:
   flat while the foot is on the ground, rising during swing. Its gradient g = dh/dt is taken
   *without* an averaging filter.
2. *Global* gradient filtering: instead of smoothing, g is normalised between its global
   minimum and maximum over the trial (robust 2nd / 98th percentiles) and thresholded at a
   fraction of that range: above = moving (swing), below = stationary (stance). The fraction is
   ``hs_threshold_ratio`` for the heel (landing) and ``to_threshold_ratio`` for the toe (take-off);
   the defaults (0.11, 0.28) were calibrated against force-plate events of the realgait trials
   at 30 Hz (benchmarks/accuracy.py), where they remove the timing bias. When the ankle stands in
   for a missing heel marker, the landing uses ``hs_ankle_threshold_ratio`` (default 0.17 since
   version 3): the ankle still moves forward while the foot rolls flat after the heel's contact,
   so the heel's threshold lands it ~20 ms late (benchmarks/event_calibration.py checks the
   value leave-one-subject-out).
3. *Regrouping iteratively*: stationary runs shorter than ``min_stance_s`` inside a swing and
   moving runs shorter than ``min_swing_s`` (or moving less than ``min_swing_m``) are merged
   into their neighbours, repeatedly, until the grouping no longer changes. The paper does not
   give the order within a pass; ``regroup_order = "swing-first"`` (default since version 2)
   first drops moving runs that cannot be swings, then merges short stationary runs; version 1
   (``"stance-first"``) merged first, so a noise blip just after a landing (two or three
   samples above the threshold) could pull the landing onto itself (+30-70 ms outliers).
   Runs cut by the trial's start or end (or a data gap) only need to advance the foot by
   ``edge_swing_m`` (default 1 cm, five times the 2 mm marker noise; version 1: min_swing_m / 4
   = 2.5 cm), so a landing that the recording catches in its first samples is still seen.
4. Each swing contains one inflection point of h (the gradient's maximum, mid-swing). The
   search runs from that inflection point towards the stance plateau (the gradient's global
   minimum level): heel strike is where the heel's gradient falls through the threshold after
   the inflection point; toe off is where the toe's gradient (the heel's when there is no toe
   marker) rises through it before the inflection point.
5. With ``hs_signal = "vertical"`` the heel strike is instead the heel's lowest vertical
   position between the inflection point and the plateau (a local extremum of v(t)).
6. Sub-frame location: threshold crossings are interpolated linearly between samples,
   extrema by a 3-point parabola.
7. Events must be bracketed by data (version 4): a heel strike or toe off within
   ``edge_guard_frames`` of the recording's frames (default 1.5) from the first / last sample of
   the data or of a gap in its trajectory is refused. A recording that starts in mid-stance can
   show a 1-2 cm edge wobble of the heel in its first frame, which the edge rule of point 3 took
   for the end of a swing: a heel strike at t = 0.02 s that never happened (kinegait demo,
   S02_T01). A crossing that close to the edge is not bracketed by data on both sides, whether
   the foot really landed there or not. 0 = version 3.
8. Landing check (version 5, ``landing_check``; not in the paper): on some landings the heel's
   forward speed falls through the threshold while the heel is still 1-2 cm above its contact
   height, and its last descent is almost purely vertical, so the forward-speed rule fires
   30-90 ms early (realgait, force plates). When the rule fires with the heel more than
   ``landing_height_mm`` above its lowest point within the next ``landing_window_s``, the heel
   strike moves to where the heel first comes within ``landing_tolerance_mm`` of that lowest
   point. Heights are read on the heel's vertical trajectory smoothed by a centred moving
   average of ``landing_smooth_s`` (camera-grade jitter of a few mm would otherwise decide it);
   the height limit and the tolerance are at least ``landing_height_jitters`` /
   ``landing_tolerance_jitters`` times the heel's jitter about that track while the foot is
   stationary (robust SD), so a noisy camera's random dips are not taken for the contact
   height (on mocap the jitter is well below a mm and the mm values decide). The arrival is
   located sub-frame by linear interpolation, like the threshold crossings.
   Heel markers only: an ankle standing in for the heel has its own threshold (point 2).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from kinegait.stages.common.events import EDGE_GUARD_FRAMES, EventConfig, EventDetector, bracketed, make
from kinegait.stages.common.gaitprep import SagittalTrial, prepare
from kinegait.stages.common.sagittal import crossing, fill_short_nans, index_to_time, parabolic_vertex, runs
from pydantic import Field

from kinegait.artifacts import Markers

#: Landing threshold when the ankle stands in for the heel (see module doc, point 2).
HS_ANKLE_THRESHOLD_RATIO: float | None = 0.17
#: Landing check defaults (module doc, point 8). Off: leave-one-subject-out on the realgait trials
#: it lowers the held-out heel-strike MAE (13.8 -> 12.2 ms) but widens the swing-duration error's
#: SD (5.1 -> 6.2 %; benchmarks/event_calibration.py). Height and tolerance: the fit on all
#: subjects (5 mm, 1 mm). The jitter factors were set on generated gait (seed 11): the smallest
#: height factor of 2, 3, 4, 6 that set the check off on none of its 2-4 mm noise landings.
LANDING_CHECK = False
LANDING_HEIGHT_MM = 5.0
LANDING_TOLERANCE_MM = 1.0
LANDING_WINDOW_S = 0.15
LANDING_SMOOTH_S = 0.1
LANDING_HEIGHT_JITTERS = 6.0
LANDING_TOLERANCE_JITTERS = 2.0


def smooth_nan(y: np.ndarray, width: int) -> np.ndarray:
    """Centred moving average of ``y`` over ``width`` (odd) samples, ignoring NaNs (NaN stays NaN)."""
    if width <= 1:
        return np.array(y, dtype=np.float64, copy=True)
    ok = np.isfinite(y)
    k = np.ones(width)
    num = np.convolve(np.where(ok, y, 0.0), k, mode="same")
    den = np.convolve(ok.astype(np.float64), k, mode="same")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(ok & (den > 0), num / np.maximum(den, 1.0), np.nan)


def heel_jitter_m(v: np.ndarray, v_smooth: np.ndarray, still: np.ndarray) -> float:
    """Robust SD (1.4826 MAD) of the heel's vertical position about its smoothed track while the
    foot is stationary (``still``), m; 0 when fewer than 10 such samples."""
    ok = still & np.isfinite(v) & np.isfinite(v_smooth)
    return 1.4826 * float(np.median(np.abs(v - v_smooth)[ok])) if ok.sum() >= 10 else 0.0


def landing_index(v_smooth: np.ndarray, x: float, height_m: float, tolerance_m: float, window: int) -> float:
    """Fractional sample index of the heel strike after the landing check (module doc, point 8).

    ``v_smooth``: the heel's smoothed vertical position, m; ``x``: the gradient rule's heel strike
    (fractional index); ``window``: samples looked ahead for the contact height. Returns ``x``
    unchanged when the heel is within ``height_m`` of its lowest point already (or heights are unknown).
    """
    n = len(v_smooth)
    i0 = int(np.floor(x))
    seg = v_smooth[i0:min(n, i0 + window + 1)]
    if i0 + 1 >= n or np.isfinite(seg).sum() < 2:
        return x
    floor_m = float(np.nanmin(seg))
    at = float(np.interp(x, [i0, i0 + 1], v_smooth[i0:i0 + 2]))
    if not np.isfinite(at) or at - floor_m <= height_m:
        return x
    level = floor_m + tolerance_m
    near = np.flatnonzero(np.nan_to_num(seg[1:], nan=np.inf) <= level)
    if not near.size:
        return x  # lowest at the rule's own sample and rising after it: not a landing still to come
    return max(x, crossing(v_smooth, i0 + int(near[0]), level))


def swing_segments(time_s: np.ndarray, h: np.ndarray, threshold_ratio: float = 0.1, min_stance_s: float = 0.08,
                   min_swing_s: float = 0.15, min_swing_m: float = 0.1, max_iter: int = 20, lo_pct: float = 25.0,
                   hi_pct: float = 95.0, swing_first: bool = False,
                   edge_swing_m: float | None = None) -> tuple[np.ndarray, float, list[tuple[int, int]]]:
    """Gradient, threshold (m/s) and swing runs [a, b) of a foot marker's forward position ``h``.

    Each regrouping pass merges short stationary runs into the swing around them, then drops
    moving runs that are too short or too small to be swings; ``swing_first`` drops first
    (so a noise blip just after a landing cannot pull the landing onto itself). Runs cut by the
    trial's start or end (or a data gap) need to advance the foot by ``edge_swing_m`` only
    (default ``min_swing_m / 4``).
    """
    edge_m = 0.25 * min_swing_m if edge_swing_m is None else edge_swing_m
    n = len(time_s)
    if n < 3 or np.isfinite(h).sum() < 3:
        return np.full(n, np.nan), float("nan"), []
    rate = 1.0 / float(np.median(np.diff(time_s)))
    hh = fill_short_nans(h, max(1, int(0.05 * rate)))
    g = np.gradient(hh, time_s)
    lo, hi = np.nanpercentile(g, lo_pct), np.nanpercentile(g, hi_pct)
    thr = float(lo + threshold_ratio * (hi - lo))
    moving = np.where(np.isfinite(g), g > thr, False)
    finite = np.isfinite(g)
    def merge_stances() -> None:
        for a, b in runs(~moving & finite):
            if a > 0 and b < n and moving[a - 1] and moving[b] and (time_s[b - 1] - time_s[a]) < min_stance_s:
                moving[a:b] = True

    def drop_non_swings() -> None:
        for a, b in runs(moving):
            dist = np.nanmax(hh[a:b]) - np.nanmin(hh[a:b]) if b > a else 0.0
            cut = a == 0 or b == n or not (finite[a - 1] and finite[b])
            if cut:
                if b - a < 2 or dist < edge_m:
                    moving[a:b] = False
            elif (time_s[b - 1] - time_s[a]) < min_swing_s or dist < min_swing_m:
                moving[a:b] = False

    for _ in range(max_iter):
        before = moving.copy()
        for step in ((drop_non_swings, merge_stances) if swing_first else (merge_stances, drop_non_swings)):
            step()
        if np.array_equal(before, moving):
            break
    return g, thr, runs(moving)


def gradient_events(trial: SagittalTrial, hs_threshold_ratio: float = 0.11, to_threshold_ratio: float = 0.28,
                    min_stance_s: float = 0.08, min_swing_s: float = 0.15, min_swing_m: float = 0.1,
                    hs_signal: Literal["horizontal", "vertical"] = "horizontal", refine: bool = True,
                    swing_first: bool = True, edge_swing_m: float | None = 0.01,
                    hs_ankle_threshold_ratio: float | None = HS_ANKLE_THRESHOLD_RATIO,
                    edge_guard_frames: float = EDGE_GUARD_FRAMES, landing_check: bool = LANDING_CHECK,
                    landing_height_mm: float = LANDING_HEIGHT_MM, landing_tolerance_mm: float = LANDING_TOLERANCE_MM,
                    landing_window_s: float = LANDING_WINDOW_S, landing_smooth_s: float = LANDING_SMOOTH_S,
                    landing_height_jitters: float = LANDING_HEIGHT_JITTERS,
                    landing_tolerance_jitters: float = LANDING_TOLERANCE_JITTERS) -> list[dict]:
    """Heel strikes and toe offs of both sides by the paper's global gradient method (module doc).

    ``landing_check`` and the ``landing_*`` values: module doc, point 8 (heel markers only, the
    horizontal heel-strike signal only; False = version 4).

    ``hs_ankle_threshold_ratio``: the landing threshold when the ankle marker stands in for a
    missing heel marker (None: ``hs_threshold_ratio``, version 2). ``edge_guard_frames``: events
    closer than this many of the recording's frames to the edge of their trajectory's data are
    refused (``stages.common.events.bracketed``; 0: version 3).
    ``swing_first=False, edge_swing_m=None, hs_ankle_threshold_ratio=None, edge_guard_frames=0``
    reproduce version 1 (see ``swing_segments``); the last two, version 2; the last, version 3."""
    t = trial.time_s
    n = len(t)
    guard_s = edge_guard_frames * trial.source_frame_s
    out: list[dict] = []
    for side in ("L", "R"):
        heel_name, heel_h, heel_v = trial.first_available(side, ("HEE", "ANK"))
        _, toe_h, _ = trial.first_available(side, ("TOE", "HEE", "ANK"))
        ratio = hs_threshold_ratio
        if heel_name is not None and heel_name.endswith("_ANK") and hs_ankle_threshold_ratio is not None:
            ratio = hs_ankle_threshold_ratio
        g, thr, segs = swing_segments(t, heel_h, ratio, min_stance_s, min_swing_s, min_swing_m,
                                      swing_first=swing_first, edge_swing_m=edge_swing_m)
        check = landing_check and hs_signal == "horizontal" and heel_name is not None and heel_name.endswith("_HEE")
        if check:
            v_smooth = smooth_nan(heel_v, 2 * round(0.5 * landing_smooth_s * trial.rate_hz) + 1)  # odd: centred
            window = max(1, round(landing_window_s * trial.rate_hz))
            jitter_m = heel_jitter_m(heel_v, v_smooth, np.isfinite(g) & (g <= thr))
            h_m = max(1e-3 * landing_height_mm, landing_height_jitters * jitter_m)
            tol_m = max(1e-3 * landing_tolerance_mm, landing_tolerance_jitters * jitter_m)
        hs = []
        for a, b in segs:
            if b >= n or not np.isfinite(g[b]):
                continue  # the swing runs into the trial's end or a data gap: no landing seen
            infl = a + int(np.nanargmax(g[a:b]))
            if hs_signal == "vertical":
                stop = b
                while stop < n and np.isfinite(g[stop]) and g[stop] <= thr:
                    stop += 1
                seg = heel_v[infl:stop]
                if np.isfinite(seg).sum() >= 3:
                    i = infl + int(np.nanargmin(seg))
                    hs.append(index_to_time(t, parabolic_vertex(heel_v, i) if refine else i))
                    continue
            x = crossing(g, b - 1, thr) if refine else float(b)
            if check:
                x = landing_index(v_smooth, x, h_m, tol_m, window)
                x = x if refine else float(np.ceil(x))
            hs.append(index_to_time(t, x))
        gt, thr_t, segs_t = swing_segments(t, toe_h, to_threshold_ratio, min_stance_s, min_swing_s, min_swing_m,
                                           swing_first=swing_first, edge_swing_m=edge_swing_m)
        to = []
        for a, _b in segs_t:
            if a == 0 or not np.isfinite(gt[a - 1]):
                continue  # already moving at the trial's start or after a gap: take-off not seen
            to.append(index_to_time(t, crossing(gt, a - 1, thr_t) if refine else a))
        # A heel strike is located by the swing's deceleration before it, a toe off by the
        # acceleration after it: that side must be seen for guard_s; the stance side needs a
        # finite sample below the threshold (checked above). Runs of data as swing_segments
        # sees them (short gaps bridged).
        bridge = max(1, int(0.05 * trial.rate_hz))
        hs = bracketed(hs, t, fill_short_nans(heel_h, bridge), guard_s, 0.0)
        to = bracketed(to, t, fill_short_nans(toe_h, bridge), 0.0, guard_s)
        out += make(side, "heel_strike", hs) + make(side, "toe_off", to)
    return sorted(out, key=lambda e: e["time_s"])


class GradientConfig(EventConfig):
    rate_hz: float = Field(100.0, gt=0, description="resampling rate before detection (paper: 100 frames/s), Hz")
    hs_threshold_ratio: float = Field(0.11, gt=0, lt=1, description="heel gradient threshold (landing), fraction of the global gradient range (ratio)")
    to_threshold_ratio: float = Field(0.28, gt=0, lt=1, description="toe gradient threshold (take-off), fraction of the global gradient range (ratio)")
    min_stance_s: float = Field(0.08, ge=0, description="shorter stationary runs inside a swing are regrouped into it, s")
    min_swing_s: float = Field(0.15, ge=0, description="shorter moving runs are regrouped into the stance, s")
    min_swing_m: float = Field(0.1, ge=0, description="moving runs that advance the foot less than this are not swings, m")
    hs_signal: Literal["horizontal", "vertical"] = Field(
        "horizontal", description="heel strike from the horizontal gradient or the vertical minimum (trajectory)")
    regroup_order: Literal["swing-first", "stance-first"] = Field(
        "swing-first", description="order within a regrouping pass: drop non-swings first, or merge short stances "
                                   "first (version 1) (choice)")
    edge_swing_m: float = Field(
        0.01, ge=0.0, description="a moving run cut by the trial's edge or a gap must advance the foot this far "
                                  "(version 1: 0.025 = min_swing_m / 4), m")
    subframe: bool = Field(True, description="locate events below sample resolution (interpolated crossings)")
    hs_ankle_threshold_ratio: float | None = Field(
        HS_ANKLE_THRESHOLD_RATIO, gt=0.0, lt=1.0,
        description="landing threshold when the ankle stands in for a missing heel marker, fraction of the global "
                    "gradient range; None = hs_threshold_ratio (version 2) (ratio)")
    edge_guard_frames: float = Field(
        EDGE_GUARD_FRAMES, ge=0.0,
        description="events closer than this to the first / last sample of their trajectory's data (the "
                    "recording's edges or a gap) are not bracketed by data and refused; 0 = version 3, frames")
    landing_check: bool = Field(
        LANDING_CHECK, description="move a heel strike that fires while the heel is still above its contact height "
                                   "to the heel's arrival there (module doc, point 8; heel markers only); False = "
                                   "version 4")
    landing_height_mm: float = Field(
        LANDING_HEIGHT_MM, gt=0.0, description="landing check: the heel higher than this above its lowest point in "
                                               "the window when the gradient rule fires is still landing, mm")
    landing_tolerance_mm: float = Field(
        LANDING_TOLERANCE_MM, ge=0.0, description="landing check: the heel has landed within this of its lowest "
                                                  "point, mm")
    landing_window_s: float = Field(
        LANDING_WINDOW_S, gt=0.0, description="landing check: the heel's lowest point is searched this long after "
                                              "the gradient rule's heel strike, s")
    landing_smooth_s: float = Field(
        LANDING_SMOOTH_S, ge=0.0, description="landing check: width of the centred moving average of the heel's "
                                              "vertical trajectory the heights are read on, s")
    landing_height_jitters: float = Field(
        LANDING_HEIGHT_JITTERS, ge=0.0, description="landing check: the height limit is at least this many times "
                                                    "the heel's vertical jitter about its smoothed track during "
                                                    "stance (noisy cameras), ratio")
    landing_tolerance_jitters: float = Field(
        LANDING_TOLERANCE_JITTERS, ge=0.0, description="landing check: the tolerance is at least this many times "
                                                       "the heel's vertical jitter, ratio")


def run_gradient(markers: Markers, c: GradientConfig) -> list[dict]:
    """The events of ``markers`` with config ``c`` (kept for callers from before the family base:
    ``GradientEvents(c).detect(prepare(markers, c.rate_hz))``)."""
    return GradientEvents(c).detect(prepare(markers, c.rate_hz))


class GradientEvents(EventDetector):
    """Gait events by the paper's global gradient filtering of heel/toe trajectories (II-D)."""

    name = "events-gradient"
    # 5: optional landing check for heel strikes (landing_check, module doc point 8), off by
    # default: with it off the events are version 4's
    version = "5"
    Config = GradientConfig
    config: GradientConfig  # what Stage.__init__ stores (typed StageConfig there)

    def detect(self, trial: SagittalTrial) -> list[dict]:
        c = self.config
        return gradient_events(trial, c.hs_threshold_ratio, c.to_threshold_ratio, c.min_stance_s, c.min_swing_s,
                               c.min_swing_m, c.hs_signal, c.subframe, c.regroup_order == "swing-first",
                               c.edge_swing_m, c.hs_ankle_threshold_ratio, c.edge_guard_frames, c.landing_check,
                               c.landing_height_mm, c.landing_tolerance_mm, c.landing_window_s, c.landing_smooth_s,
                               c.landing_height_jitters, c.landing_tolerance_jitters)
