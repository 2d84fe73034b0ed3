"""Spatio-temporal gait parameters and the normalised knee curve from events (paper, II-D).

Definitions (times in seconds from the first frame, lengths metres along the walking direction):

* stride of side S: from a heel strike of S to the next heel strike of S; stance = toe off of S
  minus the first heel strike, swing = the second heel strike minus the toe off.
* step: from a heel strike of one foot to the next heel strike of the other; its side is the
  leading (striking) foot.
* lengths, ``length_method = "flat-foot"`` (the paper's window matching): during each stance the
  heel's forward position is stable; psi is the mean heel position in the window of
  ``flat_window_s`` whose position range is smallest (window matching between the stance's
  inflection points, i.e. from heel strike to toe off). With psi_0, psi_1, psi_2 the flat
  positions of three successive stances (feet alternating), step = psi_1 - psi_0 and stride =
  psi_2 - psi_0. ``"heel-strike"``: the heels' forward distance at the leading heel strike
  (step) and the heel's displacement between its heel strikes (stride). Both are reported.
* double support: from a heel strike to the other foot's toe off plus from the other foot's
  heel strike to this foot's toe off.
* gait phases (Perry): initial contact 0 %, loading response until the opposite toe off, mid
  stance until halfway to the opposite heel strike (heel rise is not detected), terminal stance
  until the opposite heel strike, pre-swing until toe off, then initial, mid and terminal swing
  in thirds of the swing.
* symmetry index SI = (X_R - X_L) / (0.5 (X_R + X_L)) x 100 (Robinson 1987).
* knee peak flexion of a stride: the largest knee angle of its normalised cycle, given only where
  the knee angle is known throughout its swing (else null, with a quality note).
"""

from __future__ import annotations

import itertools
import warnings
from typing import Any, ClassVar, Literal

import numpy as np
from kinegait.stages.common.gaitprep import SagittalTrial, prepare
from kinegait.stages.common.sagittal import knee_angle_deg
from pydantic import Field, model_validator

from kinegait.artifacts import Artifact, GaitEvents, GaitResult, Markers
from kinegait.gait_report import GaitReport
from kinegait.stage import AnalyzeStage, Port, StageConfig, StageContext

SIDES = ("L", "R")
KEY_PARTS = ("HIP", "KNE", "ANK", "HEE", "TOE")


class SpatioTemporalConfig(StageConfig):
    rate_hz: float = Field(100.0, gt=0, description="resampling rate of the trajectories (paper: 100 frames/s), Hz")
    max_gap_s: float = Field(0.3, ge=0, description="longest time gap between samples bridged by resampling, s")
    length_method: Literal["flat-foot", "heel-strike"] = Field(
        "flat-foot", description="step/stride length from flat-foot heel positions (window matching) or at heel strike")
    flat_window_s: float = Field(0.1, gt=0, description="window matched to find the flat-foot heel position, s")
    min_stride_s: float = Field(0.5, gt=0, description="shorter strides are implausible and excluded, s")
    max_stride_s: float = Field(3.0, gt=0, description="longer strides are excluded (a missed heel strike), s")
    max_filled_fraction: float = Field(0.3, ge=0, le=1, description="strides whose key markers are filled in more than this fraction are excluded (ratio)")
    max_invalid_fraction: float = Field(0.1, ge=0, le=1, description="strides with more invalid (outside the scene region) frames are excluded (ratio)")
    cycle_points: int = Field(101, ge=2, description="samples of the normalised gait cycle 0..100 %, samples")
    knee_hip_fallback: bool = Field(True, description="use the other side's hip marker for the knee angle where this side's is missing")
    hip_marker: Literal["trochanter", "asis", "joint-centre"] = Field(
        "trochanter", description="what the HIP markers are: the model's greater trochanter, or (motion-capture files) "
                                  "the ASIS, shifted to the hip joint centre for the knee angle (Bell et al. 1989), or "
                                  "a hip joint centre (choice)")
    asis_distance_m: float = Field(
        0.0, ge=0.0, description="inter-ASIS distance for hip_marker 'asis'; 0 = measured between the two hip markers "
                                 "(3-D median over >= 10 frames, 0.15-0.40 m), else 0.24 m, m")

    @model_validator(mode="after")
    def _stride_bounds(self) -> SpatioTemporalConfig:
        if self.min_stride_s >= self.max_stride_s:
            raise ValueError(f"min_stride_s ({self.min_stride_s}) must be below max_stride_s ({self.max_stride_s})")
        return self


def _stat(values: list[float | None]) -> dict[str, Any]:
    v = np.array([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if v.size == 0:
        return {"mean": None, "sd": None, "n": 0}
    # one value has no SD (the sample SD needs two): null, as the server's aggregates have it, not 0.0,
    # which the report printed as "21.5 ± 0.0 (n=1)", no variability
    return {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if v.size > 1 else None, "n": int(v.size)}


def symmetry_index(right: float | None, left: float | None) -> float | None:
    """SI = (R - L) / (0.5 (R + L)) x 100 (Robinson 1987); None when undefined."""
    if right is None or left is None or not np.isfinite(right) or not np.isfinite(left) or (right + left) == 0:
        return None
    return float((right - left) / (0.5 * (right + left)) * 100.0)


def knee_peak_deg(curve: np.ndarray, in_swing: np.ndarray) -> float | None:
    """A stride's peak knee flexion, deg: the largest value of its normalised knee curve ``curve``
    (deg, NaN = unknown), or None where the peak may lie where the knee angle is missing.

    The peak is a swing value: where part of the swing is unknown (an unfilled knee or ankle gap) the
    largest value left is not the peak (a hemiparetic's unaffected knee read 51.7 deg against the
    truth's 58.4 with the swing's peak in the gap; spatiotemporal 5). Swing flexion has one maximum,
    so a largest value inside the swing (``in_swing``, bool per sample) with known samples on both
    sides is that maximum, whatever is missing elsewhere (spatiotemporal 6: a gap in terminal swing
    after the peak dropped a peak that was seen)."""
    known = np.isfinite(curve)
    if not known.any() or not in_swing.any():
        return None
    if known[in_swing].all():
        return float(np.nanmax(curve))
    i = int(np.nanargmax(curve))
    if in_swing[i] and 0 < i < len(curve) - 1 and known[i - 1] and known[i + 1]:
        return float(curve[i])
    return None


def flat_foot_position(time_s: np.ndarray, heel_h: np.ndarray, start_s: float, end_s: float,
                       window_s: float) -> float | None:
    """psi: the mean forward heel position in the most stable ``window_s`` window of [start, end]."""
    sel = np.flatnonzero((time_s >= start_s) & (time_s <= end_s))
    if sel.size == 0:
        return None
    rate = 1.0 / float(np.median(np.diff(time_s))) if len(time_s) > 1 else 100.0
    w = max(2, round(window_s * rate))
    seg = heel_h[sel]
    if seg.size < w:
        w = seg.size
    best, best_range = None, np.inf
    for i in range(0, seg.size - w + 1):
        win = seg[i:i + w]
        if not np.all(np.isfinite(win)):
            continue
        r = float(win.max() - win.min())
        if r < best_range:
            best_range, best = r, float(win.mean())
    return best


def _at(time_s: np.ndarray, y: np.ndarray, t: float) -> float | None:
    if t < time_s[0] or t > time_s[-1]:
        return None
    v = float(np.interp(t, time_s, y))
    # interpolation across NaN gives NaN: report unknown
    return v if np.isfinite(v) else None


def normalise_cycle(time_s: np.ndarray, y: np.ndarray, start_s: float, end_s: float, points: int = 101) -> np.ndarray:
    """``y`` resampled at ``points`` equally spaced instants from ``start_s`` to ``end_s`` (0-100 %)."""
    tt = np.linspace(start_s, end_s, points)
    return np.interp(tt, time_s, y, left=np.nan, right=np.nan)


def analyze_trial(trial: SagittalTrial, events: list[dict], cfg: SpatioTemporalConfig,
                  knee: dict[str, np.ndarray]) -> dict[str, Any]:
    """Steps, strides, summary, normalised knee curves and exclusions for one trial.

    ``knee`` maps side -> knee angle (deg) on ``trial.time_s``. Returns a dict with keys
    ``steps``, ``strides``, ``excluded``, ``cycles`` (side -> (n, points) array), ``summary`` and
    ``notes`` (quality notes for the report, e.g. a stride without its knee peak flexion).
    """
    t = trial.time_s
    ev = sorted(events, key=lambda e: e["time_s"])
    hs = {s: [e["time_s"] for e in ev if e["side"] == s and e["kind"] == "heel_strike"] for s in SIDES}
    to = {s: [e["time_s"] for e in ev if e["side"] == s and e["kind"] == "toe_off"] for s in SIDES}
    heel = {s: trial.first_available(s, ("HEE", "ANK"))[1] for s in SIDES}
    other = {"L": "R", "R": "L"}

    def stance_end(side: str, t_hs: float) -> float:
        nxt = [x for x in to[side] if x > t_hs]
        return nxt[0] if nxt else min(t_hs + 0.6, float(t[-1]))

    psi_cache: dict[tuple[str, float], float | None] = {}

    def psi(side: str, t_hs: float) -> float | None:
        key = (side, t_hs)
        if key not in psi_cache:
            psi_cache[key] = flat_foot_position(t, heel[side], t_hs, stance_end(side, t_hs), cfg.flat_window_s)
        return psi_cache[key]

    key_idx = {s: [trial.labels.index(f"{s}_{p}") for p in KEY_PARTS if f"{s}_{p}" in trial.labels] for s in SIDES}
    strides: list[dict[str, Any]] = []
    excluded: list[dict[str, Any]] = []
    notes: list[str] = []
    cycles: dict[str, list[np.ndarray]] = {s: [] for s in SIDES}
    for s in SIDES:
        for i, t0 in enumerate(hs[s]):
            if i + 1 >= len(hs[s]):
                excluded.append({"side": s, "start_s": t0, "reason": "incomplete: no following heel strike of this foot"})
                continue
            t1 = hs[s][i + 1]
            dur = t1 - t0
            offs = [x for x in to[s] if t0 < x < t1]
            sel = (t >= t0) & (t <= t1)
            reason = None
            if dur < cfg.min_stride_s or dur > cfg.max_stride_s:
                reason = f"implausible duration {dur:.2f} s (allowed {cfg.min_stride_s:g}-{cfg.max_stride_s:g} s)"
            elif not offs:
                reason = "incomplete: no toe off between the heel strikes"
            elif len(offs) > 1:
                reason = f"ambiguous: {len(offs)} toe offs between the heel strikes"
            elif sel.any() and 1.0 - trial.valid[sel].mean() > cfg.max_invalid_fraction:
                # markers.valid: frames in which the identifier found enough markers of the subject (the
                # walker entering or leaving the camera's view); the old "valid scene region (% of frames
                # invalid)" read as programmer's words in the clinician's report
                reason = (f"too few markers identified in {100 * (1 - trial.valid[sel].mean()):.0f} % of its frames "
                          f"(at most {100 * cfg.max_invalid_fraction:.0f} % allowed)")
            elif sel.any() and key_idx[s] and trial.filled[sel][:, key_idx[s]].mean() > cfg.max_filled_fraction:
                reason = (f"rests on gap-filled positions ({100 * trial.filled[sel][:, key_idx[s]].mean():.0f} % of "
                          f"its hip, knee, ankle, heel and toe marker samples, at most "
                          f"{100 * cfg.max_filled_fraction:.0f} % allowed)")
            elif sel.any() and np.isnan(heel[s][sel]).mean() > cfg.max_invalid_fraction:
                reason = "heel marker missing in the stride"
            if reason:
                excluded.append({"side": s, "start_s": t0, "reason": reason})
                continue
            t_off = offs[0]
            p0, p2 = psi(s, t0), psi(s, t1)
            h0, h1 = _at(t, heel[s], t0), _at(t, heel[s], t1)
            length_ff = (p2 - p0) if p0 is not None and p2 is not None else None
            length_hs = (h1 - h0) if h0 is not None and h1 is not None else None
            stance, swing = t_off - t0, t1 - t_off
            o = other[s]
            c_to = [x for x in to[o] if t0 < x < t_off]
            c_hs = [x for x in hs[o] if t0 < x < t_off]
            ds = None
            phases = None
            if c_to and c_hs and c_hs[-1] > c_to[0]:
                ds = (c_to[0] - t0) + (t_off - c_hs[-1])
                def pct(x: float, t0: float = t0, dur: float = dur) -> float:
                    return float(100.0 * (x - t0) / dur)

                phases = {"initial_contact": 0.0, "loading_response": 0.0, "mid_stance": pct(c_to[0]),
                          "terminal_stance": pct(0.5 * (c_to[0] + c_hs[-1])), "pre_swing": pct(c_hs[-1]),
                          "initial_swing": pct(t_off), "mid_swing": pct(t_off + swing / 3),
                          "terminal_swing": pct(t_off + 2 * swing / 3)}
            curve = normalise_cycle(t, knee[s], t0, t1, cfg.cycle_points)
            cycles[s].append(curve)
            in_swing = np.linspace(0.0, 100.0, cfg.cycle_points) >= 100.0 * stance / dur
            swing_part = curve[in_swing]
            peak = knee_peak_deg(curve, in_swing)
            if peak is None and np.isfinite(curve).any():
                notes.append(f"{s} stride at {t0:.2f} s: no knee peak flexion, the knee angle is missing in "
                             f"{100 * float(np.mean(~np.isfinite(swing_part))):.0f} % of its swing")
            strides.append({
                "side": s, "start_s": t0, "end_s": t1, "duration_s": dur,
                "length_m": length_ff if cfg.length_method == "flat-foot" else length_hs,
                "length_hs_m": length_hs, "stance_s": stance, "swing_s": swing,
                "stance_pct": 100 * stance / dur, "swing_pct": 100 * swing / dur,
                "double_support_s": ds, "double_support_pct": None if ds is None else 100 * ds / dur,
                "phases_pct": phases, "knee_peak_flexion_deg": peak,
            })
    strides.sort(key=lambda x: x["start_s"])

    steps: list[dict[str, Any]] = []
    all_hs = sorted((x, s) for s in SIDES for x in hs[s])
    for (ta, sa), (tb, sb) in itertools.pairwise(all_hs):
        if sa == sb or not (0.2 <= tb - ta <= cfg.max_stride_s / 2):
            continue
        pa, pb = psi(sa, ta), psi(sb, tb)
        ha, hb = _at(t, heel[sa], tb), _at(t, heel[sb], tb)
        len_ff = (pb - pa) if pa is not None and pb is not None else None
        len_hs = (hb - ha) if ha is not None and hb is not None else None
        steps.append({"side": sb, "start_s": ta, "end_s": tb, "duration_s": tb - ta,
                      "length_m": len_ff if cfg.length_method == "flat-foot" else len_hs, "length_hs_m": len_hs})

    summary = summarise(steps, strides)
    return {"steps": steps, "strides": strides, "excluded": excluded, "summary": summary, "notes": notes,
            "cycles": {s: (np.array(cycles[s]) if cycles[s] else np.zeros((0, cfg.cycle_points))) for s in SIDES}}


def summarise(steps: list[dict[str, Any]], strides: list[dict[str, Any]]) -> dict[str, Any]:
    """Means/SDs, cadence, speed, per-side stats and symmetry indices (gait_report.Summary)."""
    st = lambda key, rows: _stat([r.get(key) for r in rows])  # noqa: E731
    step_times = [r["duration_s"] for r in steps]
    cadence = 60.0 / float(np.mean(step_times)) if step_times else None
    lens = [r["length_m"] for r in strides if r["length_m"] is not None]
    durs = [r["duration_s"] for r in strides if r["length_m"] is not None]
    speed = float(np.mean(lens) / np.mean(durs)) if lens else None
    if speed is None and cadence:
        sl = [r["length_m"] for r in steps if r["length_m"] is not None]
        speed = float(np.mean(sl) * cadence / 60.0) if sl else None
    per_side_keys = {"step_length_m": steps, "step_time_s": steps, "stride_length_m": strides,
                     "stride_time_s": strides, "stance_s": strides, "swing_s": strides, "stance_pct": strides,
                     "swing_pct": strides, "double_support_pct": strides, "knee_peak_flexion_deg": strides}
    field_of = {"step_length_m": "length_m", "step_time_s": "duration_s", "stride_length_m": "length_m",
                "stride_time_s": "duration_s"}
    per_side: dict[str, dict[str, Any]] = {}
    si: dict[str, float | None] = {}
    for key, rows in per_side_keys.items():
        f = field_of.get(key, key)
        per_side[key] = {s: _stat([r.get(f) for r in rows if r["side"] == s]) for s in SIDES}
        si[key] = symmetry_index(per_side[key]["R"]["mean"], per_side[key]["L"]["mean"])
    return {
        "cadence_steps_per_min": cadence, "speed_m_per_s": speed,
        "step_length_m": st("length_m", steps), "stride_length_m": st("length_m", strides),
        "stride_time_s": st("duration_s", strides), "stance_pct": st("stance_pct", strides),
        "swing_pct": st("swing_pct", strides), "double_support_pct": st("double_support_pct", strides),
        "step_time_s": st("duration_s", steps), "per_side": per_side, "symmetry_index_pct": si,
        "n_steps": len(steps), "n_strides": len(strides),
    }


def _none(x: float) -> float | None:
    return None if not np.isfinite(x) else round(float(x), 3)


def build_report(ctx_trial_id: str, subject: str, manifest: dict[str, str], markers: Markers, trial: SagittalTrial,
                 events: list[dict], knee: dict[str, np.ndarray], res: dict[str, Any],
                 provenance: dict[str, Any]) -> dict[str, Any]:
    """The gait.json document (validated against :class:`kinegait.gait_report.GaitReport`)."""
    pos = np.asarray(markers.position_m)
    filled = np.asarray(markers.filled)
    n = pos.shape[0]
    seen = np.all(np.isfinite(pos), axis=-1) & ~filled if n else np.zeros((0, len(markers.labels)), bool)
    found = {lab: (float(seen[:, j].mean()) if n else 0.0) for j, lab in enumerate(markers.labels)}
    present = np.all(np.isfinite(pos), axis=-1) if n else seen
    filled_frac = float(filled[present].mean()) if present.any() else 0.0
    notes: list[str] = []
    edge = sorted({g["marker"] for g in markers.gaps if g.get("reason") == "at the trial's start or end"})
    for g in markers.gaps:
        if g.get("reason") not in ("never found", "at the trial's start or end"):
            # start_s / end_s are the first and last missing samples, while the fill's limit is on the time
            # between the samples around the gap: "4.00-4.27 s (longer than max_gap_s=0.3 s)" read as a
            # contradiction, so the note gives that time too
            dur = g.get("duration_s")
            around = f"{dur:.2f} s between the samples around it, " if isinstance(dur, int | float) else ""
            notes.append(f"{g['marker']} not seen from {g['start_s']:.2f} to {g['end_s']:.2f} s and not filled "
                         f"({around}{g.get('reason', '')})")
    if edge:
        notes.append("not seen at the start or end of the recording (not filled): " + ", ".join(edge))
    never = [g["marker"] for g in markers.gaps if g.get("reason") == "never found"]
    if never:
        notes.append("markers never found: " + ", ".join(never))
    for s in SIDES:
        if not trial.has(f"{s}_HEE") and trial.has(f"{s}_ANK"):
            notes.append(f"{s}: no heel marker, the ankle marker stands in for it")
    if not res["strides"]:
        notes.append("no complete stride: stride, stance and swing values are unavailable")
    notes.extend(res.get("notes", []))
    cyc = {}
    for s in SIDES:
        c = res["cycles"][s]
        if c.shape[0]:
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns where a marker was missing
                m = np.nanmean(c, axis=0)
                sd = np.nanstd(c, axis=0, ddof=1) if c.shape[0] > 1 else np.full(c.shape[1], np.nan)  # null
            cyc[s] = {"n": int(c.shape[0]), "mean": [_none(x) for x in m], "sd": [_none(x) for x in sd]}
    report = {
        "trial": ctx_trial_id, "subject": subject, "manifest": manifest,
        "events": [{"side": e["side"], "kind": e["kind"], "time_s": round(float(e["time_s"]), 5)} for e in events],
        "steps": res["steps"], "strides": res["strides"],
        "knee_angle": {"time_s": [round(float(x), 4) for x in trial.time_s],
                       "L": [_none(x) for x in knee["L"]], "R": [_none(x) for x in knee["R"]]},
        "knee_cycle": cyc,
        "summary": res["summary"],
        "quality": {"markers_found": found, "filled_fraction": filled_frac,
                    "excluded_strides": res["excluded"], "notes": notes,
                    "unfilled_gaps": list(markers.gaps)},
        "provenance": provenance,
    }
    return GaitReport.model_validate(report).model_dump(mode="json")


#: Hip joint centre from the ASIS in adults, fractions of the inter-ASIS distance: 22 % posterior
#: and 30 % distal (Bell, Brand & Pedersen 1989, Hum Mov Sci 8:3-16, Tylkowski's approach).
HJC_FROM_ASIS = (0.22, 0.30)
DEFAULT_ASIS_DISTANCE_M = 0.24  # typical adult inter-ASIS distance, used when it cannot be measured


#: Inter-ASIS distances outside this range (m) are not a pelvis (adults ~0.20-0.30 m): a hip label on something else
ASIS_DISTANCE_RANGE_M = (0.15, 0.40)
#: Frames with both hip markers that a measured inter-ASIS distance needs
ASIS_MIN_FRAMES = 10


def asis_distance(markers: Markers, min_frames: int = ASIS_MIN_FRAMES) -> float | None:
    """Median 3-D distance between the two HIP markers (m); None when both are seen in fewer than
    ``min_frames`` frames or the median lies outside :data:`ASIS_DISTANCE_RANGE_M`. Seen by a depth
    camera the far hip is hidden behind the trunk: the few frames a far-hip label has are often
    another marker (a render of realgait s06 had one, 1.19 m from the near hip, which shifted the
    estimated joint centres by 0.26 / 0.36 m and the knee angle by ~80 deg)."""
    if "L_HIP" not in markers.labels or "R_HIP" not in markers.labels:
        return None
    pos = np.asarray(markers.position_m)
    d = np.linalg.norm(pos[:, markers.labels.index("L_HIP")] - pos[:, markers.labels.index("R_HIP")], axis=-1)
    d = d[np.isfinite(d)]
    if d.size < min_frames:
        return None
    med = float(np.median(d))
    lo, hi = ASIS_DISTANCE_RANGE_M
    return med if lo <= med <= hi else None


def hjc_from_asis(hip_h: np.ndarray, hip_v: np.ndarray, width_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Sagittal hip joint centre (h forward, v up; m) from ASIS trajectories: posterior and distal
    shifts of :data:`HJC_FROM_ASIS` x ``width_m`` along the walking direction and the vertical
    (the pelvis' tilt, ~10 deg in gait, is neglected)."""
    back, down = HJC_FROM_ASIS
    return hip_h - back * width_m, hip_v - down * width_m


def knee_angles(markers: Markers, trial: SagittalTrial, hip_fallback: bool = True,
                notes: list[str] | None = None, hip_marker: str = "trochanter",
                asis_distance_m: float = 0.0) -> dict[str, np.ndarray]:
    """Knee angle per side (deg) on the resampled grid; NaN where hip, knee or ankle is missing.

    With ``hip_fallback`` a frame without this side's hip marker uses the other side's: the two
    greater trochanters differ mainly laterally, which the sagittal projection removes (the far
    hip is usually hidden from the camera by the trunk). Such use is added to ``notes``.
    ``hip_marker = "asis"``: the hip markers are anterior superior iliac spines (most motion-capture
    marker sets); the thigh then starts at the hip joint centre estimated from them
    (:func:`hjc_from_asis`); an ASIS ~5 cm anterior of the joint centre tilts the thigh forward
    and reads ~5 deg less flexion.
    """
    measured = None if asis_distance_m else asis_distance(markers)
    width = asis_distance_m or measured or DEFAULT_ASIS_DISTANCE_M
    if hip_marker == "asis" and notes is not None:
        how = ("given" if asis_distance_m else "measured" if measured else
               f"typical adult value: both hip markers seen in fewer than {ASIS_MIN_FRAMES} frames or not "
               f"{ASIS_DISTANCE_RANGE_M[0]:.2f}-{ASIS_DISTANCE_RANGE_M[1]:.2f} m apart")
        notes.append(f"knee angle: hip joint centre estimated from the ASIS markers (Bell 1989, inter-ASIS "
                     f"distance {width:.3f} m, {how})")
    out = {}
    for s in SIDES:
        o = "R" if s == "L" else "L"
        hip_h, hip_v = (np.array(a, copy=True) for a in trial.hv(f"{s}_HIP"))
        if hip_fallback:
            oh, ov = trial.hv(f"{o}_HIP")
            use = ~np.isfinite(hip_h) & np.isfinite(oh)
            hip_h[use], hip_v[use] = oh[use], ov[use]
            if use.any() and notes is not None:
                notes.append(f"{s} knee angle: the {o}_HIP marker stands in for {s}_HIP in {100 * use.mean():.0f} % "
                             "of the samples (sagittal projection)")
        if hip_marker == "asis":
            hip_h, hip_v = hjc_from_asis(hip_h, hip_v, width)
        knee, ank = (trial.hv(f"{s}_{p}") for p in ("KNE", "ANK"))
        # the sagittal (h, v) pairs are already projected: use them as a (forward, up) plane
        pts = [np.stack([h, v, np.zeros_like(h)], -1) for h, v in ((hip_h, hip_v), knee, ank)]
        out[s] = knee_angle_deg(pts[0], pts[1], pts[2], "+Y", "+X")
    return out


def gait_result(ctx: StageContext, markers: Markers, events: list[dict], cfg: SpatioTemporalConfig,
                provenance: dict[str, Any]) -> GaitResult:
    trial = prepare(markers, cfg.rate_hz, cfg.max_gap_s)
    if trial.time_s.size < 2:
        raise ValueError(f"trial {ctx.trial.trial_id}: {trial.time_s.size} frame(s); gait analysis needs a walking trial")
    knee_notes: list[str] = []
    knee = knee_angles(markers, trial, cfg.knee_hip_fallback, knee_notes, cfg.hip_marker, cfg.asis_distance_m)
    res = analyze_trial(trial, events, cfg, knee)
    res["notes"] = knee_notes + res.get("notes", [])
    report = build_report(ctx.trial.trial_id, ctx.trial.subject_id, dict(ctx.trial.manifest), markers, trial, events,
                          knee, res, provenance)
    n = max([res["cycles"][s].shape[0] for s in SIDES] + [0])
    cyc = np.full((2, n, cfg.cycle_points), np.nan)
    for k, s in enumerate(SIDES):
        c = res["cycles"][s]
        cyc[k, : c.shape[0]] = c
    return GaitResult(report=report, cycle_knee_deg=cyc)


class SpatioTemporal(AnalyzeStage):
    """Steps, strides, stance/swing, symmetry and the normalised knee curve from given events."""

    name = "spatiotemporal"
    # 2: hip_marker 'asis' measures the inter-ASIS distance only from >= 10 frames with both hips and within
    # 0.15-0.40 m (else 0.24 m, noted): one far-hip label on another marker had set it to 1.19 m (knee ~80 deg off)
    # 3: the SD of a single value (summary stats, knee_cycle of one stride) is null, was 0.0
    # 4: quality wording for clinicians (values unchanged): excluded strides say "too few markers identified"
    # (was "leaves the valid scene region ... frames invalid") and "gap-filled positions"; an unfilled gap's
    # note gives the time between the samples around it, which the fill's max_gap_s limits
    # 5: a stride's knee peak flexion is null where the knee angle is missing in part of its swing (the largest
    # value left was reported, 7 deg low on a hemiparetic trial), with a quality note; 6: ... unless the largest
    # value lies in the swing with known samples on both sides (knee_peak_deg: a gap after the peak dropped a seen peak)
    version = "6"
    inputs: ClassVar = {"markers": Port(Markers, "filled marker trajectories"),
                        "events": Port(GaitEvents, "heel strikes and toe offs")}
    Config = SpatioTemporalConfig

    @classmethod
    def contract_inputs(cls, n_frames: int) -> dict[str, Artifact] | None:
        from kinegait.stages.common.walker import walker_markers

        m, ev = walker_markers(duration_s=max(n_frames, 3) / 30.0 + 3.0)
        return {"markers": m, "events": GaitEvents(events=ev, method="truth")}

    def run(self, ctx: StageContext, **inputs: Artifact) -> dict[str, Artifact]:
        m: Markers = inputs["markers"]  # type: ignore[assignment]
        ev: GaitEvents = inputs["events"]  # type: ignore[assignment]
        events = [e.model_dump() for e in ev.events]
        prov = {"analyze": self.name, "version": self.version, "events_method": ev.method,
                "config": self.config.model_dump(mode="json")}
        return {"gait": gait_result(ctx, m, events, self.config, prov)}  # type: ignore[arg-type]
