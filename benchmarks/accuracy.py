"""Accuracy of the trajectory stages against ground truth (issue 5: Table I and beyond).

(a) ``realgait``: every usable real trial in ../shared/data/realgait (force-plate or C3D events,
    marker-derived lengths, knee references) read by the ``mocap`` source, resampled to 30 Hz to
    mimic the Kinect (and at the native rate for the error budget), then fill (bezier) and
    analyze alone. Truth lengths are footprint distances: each heel's (the ankle's when there is
    no heel marker) forward position at its own true heel strike, on the native-rate
    trajectories (step = leading heel at its strike - trailing heel at its previous strike).
(b) ``walker``: generated gait (stages/common/walker.py) at 30 Hz with 2 mm noise, complete truth
    (so event F1 is meaningful), healthy and asymmetric ("hemiparetic-like") cohorts.
(c) ``simulated``: end to end from rendered frames, when the simulator and image stages exist.

Usage: ``python benchmarks/accuracy.py [--quick] [--out benchmarks/results/accuracy.json]``.
Prints the tables, writes JSON and figures under benchmarks/results/.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from kinegait.stages.analyze.gait_analysis import detect_events
from kinegait.stages.analyze.spatiotemporal import SpatioTemporalConfig, gait_result
from kinegait.stages.common.gait_metrics import MATCH_TOL_S, match_events, observable_events, strides_from_events
from kinegait.stages.common.sagittal import sagittal
from kinegait.stages.fill.bezier import BezierFill

from kinegait.artifacts import Markers
from kinegait.stage import StageContext
from kinegait.store import TrialStore
from kinegait.trial import TrialInfo

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data" / "realgait"
METHODS = ("gradient", "zeni", "desailly", "oconnor")
#: Trials whose step/stride lengths are not valid truth (treadmill-like, see the data README).
NO_LENGTHS = {"gait2354_subject01_walk1"}
#: Trials not usable at all (no events / not a straight pass).
SKIP = {"walkingOptiTrack"}
#: Knee reference sides known to be bad (data README: s09 right knee reads 38-82 deg).
BAD_KNEE = {("s09_PlugInC3D", "R")}
#: Progression axes the stored metadata gets wrong (data README caveat: gait2354 is treadmill-like,
#: its stored "Z-" comes from the pelvis' near-zero drift; the subject faces and the feet step along +X).
AXIS_OVERRIDE = {"gait2354_subject01_walk1": "+X"}
#: An event is observable when its foot marker is seen within this time on both sides of it.
OBSERVABLE_S = 0.1


# ------------------------------------------------------------------------------ matching
# Event matching and stride segmentation are shared with the ablation metrics.
truth_strides = strides_from_events


def truth_steps(events: list[dict]) -> list[dict]:
    hs = sorted((e["time_s"], e["side"]) for e in events if e["kind"] == "heel_strike")
    return [{"side": sb, "start_s": ta, "end_s": tb, "duration_s": tb - ta}
            for (ta, sa), (tb, sb) in itertools.pairwise(hs) if sa != sb and 0.2 < tb - ta < 1.5]


def marker_seen(markers: Markers, event: dict, window_s: float = OBSERVABLE_S) -> bool:
    """Whether the event's foot marker (heel or ankle for a heel strike; toe, heel or ankle for a
    toe off: the detectors' choice) has samples within ``window_s`` before and after it."""
    parts = ("HEE", "ANK") if event["kind"] == "heel_strike" else ("TOE", "HEE", "ANK")
    t = np.asarray(markers.time_s)
    for p in parts:
        name = f"{event['side']}_{p}"
        if name not in markers.labels:
            continue
        ok = np.all(np.isfinite(np.asarray(markers.position_m)[:, markers.labels.index(name)]), axis=-1)
        if not ok.any():
            continue  # the detector falls back to the next marker
        dt = t[ok] - event["time_s"]
        return bool(((dt <= 0) & (dt >= -window_s)).any() and ((dt >= 0) & (dt <= window_s)).any())
    return False


def heel_at(time_s: np.ndarray, h: np.ndarray, t: float) -> float | None:
    v = float(np.interp(t, time_s, h, left=np.nan, right=np.nan))
    return v if np.isfinite(v) else None


def nearest(rows: list[dict], t0: float, side: str, tol: float = MATCH_TOL_S) -> dict | None:
    c = [r for r in rows if r["side"] == side and abs(r["start_s"] - t0) <= tol]
    return min(c, key=lambda r: abs(r["start_s"] - t0)) if c else None


# ------------------------------------------------------------------------------ one trial
def complete_runs(events: list[dict], max_gap_s: float = 0.8, min_events: int = 3) -> list[tuple[float, float]]:
    """Time spans (first, last event time, s) over which a truth event list is known complete.

    Walking's events come in a fixed cycle order: heel strike of one foot, toe off of the other,
    heel strike of that foot, toe off of the first, and so on. Any missing event breaks that
    order, so a run of consecutive truth events in cycle order, no more than ``max_gap_s`` apart,
    has every event between its first and last in the truth (force plates record only some
    contacts, annotators mark a window: elsewhere a detection without truth may be real). Runs of
    fewer than ``min_events`` events are dropped.
    """
    ev = sorted(events, key=lambda e: e["time_s"])
    runs: list[list[dict]] = []
    for e in ev:
        if runs and runs[-1]:
            last = runs[-1][-1]
            other = "L" if last["side"] == "R" else "R"
            want = (other, "toe_off") if last["kind"] == "heel_strike" else (last["side"], "heel_strike")
            if (e["side"], e["kind"]) == want and e["time_s"] - last["time_s"] <= max_gap_s:
                runs[-1].append(e)
                continue
        runs.append([e])
    return [(float(r[0]["time_s"]), float(r[-1]["time_s"])) for r in runs if len(r) >= min_events]


def run_counts(pairs: list[tuple[dict, dict | None]], det: list[dict], runs: list[tuple[float, float]],
               edge_s: float = 0.04) -> dict[str, int]:
    """Truth events, matches and detections inside the complete runs (each widened by ``edge_s``,
    about a 30 Hz frame: an event just outside a run is at least a double support away)."""
    def inside(t: float) -> bool:
        return any(a - edge_s <= t <= b + edge_s for a, b in runs)

    truth_in = [(t, d) for t, d in pairs if inside(t["time_s"])]
    matched = {id(d) for _, d in truth_in if d is not None}
    used = {id(d) for _, d in pairs if d is not None}
    extra = sum(1 for d in det if id(d) not in used and inside(d["time_s"]))
    return {"n_truth": len(truth_in), "n_matched": len(matched), "n_detected": len(matched) + extra}


def evaluate(markers: Markers, truth_ev: list[dict], truth_native: dict[str, Any], knee_ref: Any,
             trial: str, method: str, lengths_ok: bool = True, complete_truth: bool = False,
             observable: Any = None, keep_knee: bool = False) -> dict[str, Any]:
    """All comparisons for one trial and one event method (``truth_native["hip_marker"]``: what the
    trial's HIP markers are, see SpatioTemporalConfig.hip_marker). ``keep_knee``: also return the
    report's knee angle as ``_knee_angle``."""
    ctx = StageContext(trial=TrialInfo(trial_id=trial))
    filled = BezierFill().fill(ctx, markers)
    t0 = time.perf_counter()
    det = detect_events(filled, method)  # type: ignore[arg-type]
    cfg = SpatioTemporalConfig(hip_marker=truth_native.get("hip_marker", "trochanter"))
    res = gait_result(ctx, filled, det, cfg, {"events_method": method})
    seconds = time.perf_counter() - t0
    rep = res.report
    out: dict[str, Any] = {"trial": trial, "method": method, "seconds": seconds, "n_frames": int(markers.time_s.size)}
    # events
    pairs = match_events(det, truth_ev)
    ev_err = {"heel_strike": [], "toe_off": []}
    for t, d in pairs:
        if d is not None:
            ev_err[t["kind"]].append(d["time_s"] - t["time_s"])
    out["event_errors_s"] = ev_err
    out["n_truth_events"] = len(truth_ev)
    out["n_matched"] = sum(1 for _, d in pairs if d is not None)
    # a contact at the very first or last 50 ms, or while its foot's markers are missing, cannot
    # be seen by any kinematic detector
    t_end = float(markers.time_s[-1])
    obs = [(t, d) for t, d in pairs if 0.05 < t["time_s"] < t_end - 0.05 and marker_seen(filled, t)]
    out["n_truth_observable"] = len(obs)
    out["n_matched_observable"] = sum(1 for _, d in obs if d is not None)
    obs_ids = {id(t) for t, _ in obs}
    out["missed_events"] = [{"side": t["side"], "kind": t["kind"], "time_s": float(t["time_s"]),
                             "observable": id(t) in obs_ids} for t, d in pairs if d is None]
    runs = complete_runs(truth_ev)
    if runs and not complete_truth:
        out["complete_runs"] = {"spans_s": runs, **run_counts(pairs, det, runs)}
    if complete_truth:
        used = {id(d) for _, d in pairs if d is not None}
        # precision: unmatched detections count as false only where the camera could see the event
        out["n_detected"] = out["n_matched"] + sum(1 for d in det if id(d) not in used
                                                   and (observable is None or observable(d)))
    # strides / steps (temporal from truth events; lengths from native heel positions at true HS)
    th = truth_native["heel_h"]
    tt = truth_native["time_s"]
    stride_rows, step_rows = [], []
    for ts in truth_strides(truth_ev):
        est = nearest(rep["strides"], ts["start_s"], ts["side"])
        if est is None:
            continue
        row = {"side": ts["side"], "truth": dict(ts), "est": est}
        if lengths_ok:
            a, b = heel_at(tt, th[ts["side"]], ts["start_s"]), heel_at(tt, th[ts["side"]], ts["end_s"])
            row["truth"]["length_m"] = None if a is None or b is None else b - a
        stride_rows.append(row)
    for st in truth_steps(truth_ev):
        est = next((s for s in rep["steps"] if s["side"] == st["side"] and abs(s["end_s"] - st["end_s"]) <= MATCH_TOL_S), None)
        if est is None:
            continue
        row = {"side": st["side"], "truth": dict(st), "est": est}
        if lengths_ok:
            other = "L" if st["side"] == "R" else "R"
            # footprint distance: each heel where it landed (its own heel strike)
            a, b = heel_at(tt, th[other], st["start_s"]), heel_at(tt, th[st["side"]], st["end_s"])
            row["truth"]["length_m"] = None if a is None or b is None else b - a
        step_rows.append(row)
    out["strides"] = stride_rows
    out["steps"] = step_rows
    if knee_ref is not None:
        out.update(knee_errors(rep["knee_angle"], knee_ref, trial))
    if keep_knee:
        out["_knee_angle"] = rep["knee_angle"]  # popped by the caller (not saved)
    return out


def knee_series(knee_angle: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """A report's ``knee_angle`` ({time_s, L, R}, deg, None = unknown) as (time_s (N,), deg (N, 2) L, R)."""
    return (np.asarray(knee_angle["time_s"], float),
            np.array([[np.nan if v is None else v for v in knee_angle[s]] for s in "LR"], dtype=float).T)


def knee_errors(knee_angle: dict[str, Any], knee_ref: tuple[np.ndarray, np.ndarray], trial: str,
                prefix: str = "knee") -> dict[str, Any]:
    """RMSE (deg) of a report's knee angle against a reference (time_s, (N, 2) deg L, R), over the
    sides with more than 20 common samples; also with each side's mean offset removed, and the offsets."""
    kt, kd = knee_ref
    et, est_lr = knee_series(knee_angle)
    errs, offs = [], []
    for k, s in enumerate("LR"):
        if (trial, s) in BAD_KNEE:
            continue
        ref = np.interp(et, kt, kd[:, k], left=np.nan, right=np.nan)
        ok = np.isfinite(est_lr[:, k]) & np.isfinite(ref)
        if ok.sum() > 20:
            d = est_lr[ok, k] - ref[ok]
            errs.append(d)
            offs.append(float(np.mean(d)))
    if not errs:
        return {}
    d = np.concatenate(errs)
    return {f"{prefix}_rmse_deg": float(np.sqrt(np.mean(d**2))),
            f"{prefix}_rmse_offset_removed_deg": float(np.sqrt(np.mean(np.concatenate([e - e.mean() for e in errs]) ** 2))),
            f"{prefix}_offsets_deg": offs}


# ------------------------------------------------------------------------------ realgait
def load_realgait(path: Path, rate_hz: float) -> tuple[Markers, list[dict], dict[str, Any], Any]:
    from kinegait.stages.source.mocap import MocapSource

    src = MocapSource({"target_rate_hz": rate_hz})
    with tempfile.TemporaryDirectory() as d:
        info = TrialInfo(trial_id=path.stem)
        with TrialStore.create(Path(d) / "t.zarr", info) as st:
            src.materialize(StageContext(trial=info), str(path), st)
        store = TrialStore.open(Path(d) / "t.zarr")
        markers: Markers = src.load(store)["markers"]  # type: ignore[assignment]
        if path.stem in AXIS_OVERRIDE:
            markers = markers.replace(progression_axis=AXIS_OVERRIDE[path.stem])
        truth = store.root["truth"]
        events = list(truth.attrs["events"])
        hip_marker = hip_marker_kind(dict(store.root["mocap"].attrs).get("marker_sources") or {})
        knee = (truth["knee_ref_time_s"][...], truth["knee_ref_deg"][...]) if "knee_ref_deg" in truth else None
    from kinegait.stages.common.mocap_io import load_motion, map_to_model

    mo = map_to_model(load_motion(path))
    h, _v = sagittal(mo.positions_m, mo.vertical_axis, AXIS_OVERRIDE.get(path.stem, mo.progression_axis))
    heel = {}
    for s in "LR":
        j = mo.names.index(f"{s}_HEE")
        if not np.isfinite(h[:, j]).any():
            j = mo.names.index(f"{s}_ANK")
        heel[s] = h[:, j]
    return markers, events, {"time_s": mo.time_s, "heel_h": heel, "hip_marker": hip_marker}, knee


def hip_marker_kind(marker_sources: dict[str, Any]) -> str:
    """'asis', 'joint-centre' or 'trochanter' from the file markers mapped to R_HIP (e.g. RASI, R_HJC)."""
    src = " ".join(str(x) for x in (marker_sources.get("R_HIP") or [])).upper()
    if "ASI" in src:
        return "asis"
    if "HJC" in src:
        return "joint-centre"
    return "trochanter"


def realgait_trials() -> list[Path]:
    if not SHARED.is_dir():
        return []
    return sorted(p for p in SHARED.glob("*/*.npz") if p.stem not in SKIP)


# ------------------------------------------------------------------------------ walker
def walker_trials(n_subjects: int, n_trials: int, hemiparetic: bool, seed: int = 0,
                  noise_m: float = 0.002) -> list[dict[str, Any]]:
    from kinegait.stages.common.walker import WalkerParams, walk

    rng = np.random.default_rng(seed + (100 if hemiparetic else 0))
    out = []
    for s in range(n_subjects):
        T = rng.uniform(1.0, 1.25) * (1.25 if hemiparetic else 1.0)
        S = rng.uniform(1.15, 1.45) * (0.75 if hemiparetic else 1.0)
        for k in range(n_trials):
            if hemiparetic:
                stance = (0.58 + rng.uniform(-0.01, 0.01), 0.68 + rng.uniform(-0.02, 0.02))
                ratio = 0.44 + rng.uniform(-0.02, 0.02)
            else:
                stance = (0.6 + rng.uniform(-0.01, 0.01),) * 2
                ratio = 0.5 + rng.uniform(-0.01, 0.01)
            p = WalkerParams(stride_time_s=T * rng.uniform(0.97, 1.03), stride_length_m=S * rng.uniform(0.97, 1.03),
                             stance_frac=stance, step_ratio_l=ratio, rate_hz=30.0, duration_s=5.0, noise_m=noise_m,
                             seed=int(rng.integers(1 << 30)), start_phase_s=float(rng.uniform(0.1, 0.6)))
            w = walk(p)
            out.append({"trial": f"{'hemi' if hemiparetic else 'healthy'}-s{s}-t{k}", "walk": w})
    return out


def walker_markers_of(w: dict[str, Any]) -> Markers:
    from kinegait.stages.common.sagittal import MODEL_LABELS

    n = w["time_s"].size
    return Markers(labels=list(MODEL_LABELS), time_s=w["time_s"], position_m=w["position_m"],
                   centroid_px=np.full((n, 14, 2), np.nan, np.float32), confidence=np.ones((n, 14), np.float32),
                   filled=np.zeros((n, 14), bool), valid=np.ones(n, bool), frame="lab", vertical_axis="+Z",
                   progression_axis="+X")


# ------------------------------------------------------------------------------ aggregation
def icc_2_1(truth: list[float], est: list[float]) -> float | None:
    """ICC(2,1), two-way random effects, absolute agreement, single measurement (Shrout & Fleiss)."""
    y = np.column_stack([truth, est]).astype(float)
    n, k = y.shape
    if n < 5:
        return None
    grand = y.mean()
    msr = k * np.sum((y.mean(axis=1) - grand) ** 2) / (n - 1)
    msc = n * np.sum((y.mean(axis=0) - grand) ** 2) / (k - 1)
    sse = np.sum((y - y.mean(axis=1, keepdims=True) - y.mean(axis=0, keepdims=True) + grand) ** 2)
    mse = sse / ((n - 1) * (k - 1))
    den = msr + (k - 1) * mse + k * (msc - mse) / n
    return float((msr - mse) / den) if den > 0 else None


def aggregate(rows: list[dict[str, Any]], frame_s: float = 1 / 30) -> dict[str, Any]:
    def pct(key: str, kind: str) -> list[float]:
        vals = []
        for r in rows:
            for x in r[kind]:
                tv, ev = x["truth"].get(key), x["est"].get(key)
                if tv and ev is not None:
                    vals.append(100.0 * (ev - tv) / tv)
        return vals

    def absdiff(key: str, kind: str, scale: float = 1.0) -> list[float]:
        vals = []
        for r in rows:
            for x in r[kind]:
                tv, ev = x["truth"].get(key), x["est"].get(key)
                if tv is not None and ev is not None:
                    vals.append(scale * (ev - tv))
        return vals

    def ms(v: list[float]) -> dict[str, Any]:
        a = np.asarray(v, float)
        if a.size == 0:
            return {"n": 0}
        return {"n": int(a.size), "mean": float(a.mean()), "sd": float(a.std(ddof=1)) if a.size > 1 else 0.0,
                "mae": float(np.abs(a).mean())}

    stance_pp, start_err, off_err = [], [], []
    for r in rows:
        for x in r["strides"]:
            t, e = x["truth"], x["est"]
            if e.get("stance_pct") is not None:
                stance_pp.append(e["stance_pct"] - 100 * t["stance_s"] / t["duration_s"])
            if e.get("stance_s") is not None and t.get("stance_s") is not None:
                # stance error = toe-off error - opening heel-strike error: which end moves it
                start_err.append(1000 * (e["start_s"] - t["start_s"]))
                off_err.append(1000 * ((e["start_s"] + e["stance_s"]) - (t["start_s"] + t["stance_s"])))
    hs = [e for r in rows for e in r["event_errors_s"]["heel_strike"]]
    to = [e for r in rows for e in r["event_errors_s"]["toe_off"]]
    n_truth = sum(r["n_truth_events"] for r in rows)
    n_match = sum(r["n_matched"] for r in rows)
    out: dict[str, Any] = {
        "trials": len(rows),
        "table_I_pct_error": {"step": ms(pct("length_m", "steps")), "stride": ms(pct("length_m", "strides")),
                              "stance": ms(pct("stance_s", "strides")), "swing": ms(pct("swing_s", "strides"))},
        "step_length_cm": ms(absdiff("length_m", "steps", 100)),
        "step_length_hs_cm": ms([100 * (x["est"]["length_hs_m"] - x["truth"]["length_m"]) for r in rows
                                 for x in r["steps"] if x["truth"].get("length_m") is not None
                                 and x["est"].get("length_hs_m") is not None]),
        "stride_length_cm": ms(absdiff("length_m", "strides", 100)),
        "stride_length_hs_cm": ms([100 * (x["est"]["length_hs_m"] - x["truth"]["length_m"]) for r in rows
                                   for x in r["strides"] if x["truth"].get("length_m") is not None
                                   and x["est"].get("length_hs_m") is not None]),
        "heel_strike_ms": ms([1000 * e for e in hs]), "toe_off_ms": ms([1000 * e for e in to]),
        "hs_within_one_frame_pct": float(100 * np.mean(np.abs(hs) <= frame_s)) if hs else None,
        "to_within_one_frame_pct": float(100 * np.mean(np.abs(to) <= frame_s)) if to else None,
        "stance_ms": ms(absdiff("stance_s", "strides", 1000)), "swing_ms": ms(absdiff("swing_s", "strides", 1000)),
        "stance_pp": ms(stance_pp),
        "stance_budget_ms": {"opening_heel_strike": ms(start_err), "toe_off": ms(off_err)},
        "event_recall_pct": 100.0 * n_match / n_truth if n_truth else None,
    }
    if all("n_detected" in r for r in rows) and rows:
        n_det = sum(r["n_detected"] for r in rows)
        prec = n_match / n_det if n_det else 0.0
        rec = n_match / n_truth if n_truth else 0.0
        out["event_precision_pct"] = 100 * prec
        out["event_f1_pct"] = 100 * (2 * prec * rec / (prec + rec)) if prec + rec else 0.0
    cr = [r["complete_runs"] for r in rows if "complete_runs" in r]
    if cr:
        nt, nm, nd = (sum(c[k] for c in cr) for k in ("n_truth", "n_matched", "n_detected"))
        prec, rec = (nm / nd if nd else 0.0), (nm / nt if nt else 0.0)
        out["complete_runs"] = {"trials": len(cr), "n_truth": nt, "n_matched": nm, "n_detected": nd,
                                "event_precision_pct": 100 * prec, "event_recall_pct": 100 * rec,
                                "event_f1_pct": 100 * (2 * prec * rec / (prec + rec)) if prec + rec else 0.0}
    icc = {}
    for key, kind in (("length_m", "steps"), ("length_m", "strides"), ("stance_s", "strides"), ("swing_s", "strides")):
        pairs = [(x["truth"][key], x["est"][key]) for r in rows for x in r[kind]
                 if x["truth"].get(key) is not None and x["est"].get(key) is not None]
        icc[f"{kind[:-1]}_{key}"] = icc_2_1([a for a, _ in pairs], [b for _, b in pairs]) if pairs else None
    out["icc_2_1"] = icc
    n_obs = sum(r.get("n_truth_observable", 0) for r in rows)
    m_obs = sum(r.get("n_matched_observable", 0) for r in rows)
    out["event_recall_observable_pct"] = 100.0 * m_obs / n_obs if n_obs else None
    knee = [r["knee_rmse_deg"] for r in rows if "knee_rmse_deg" in r]
    knee0 = [r["knee_rmse_offset_removed_deg"] for r in rows if "knee_rmse_offset_removed_deg" in r]
    out["knee_rmse_deg"] = ms(knee)
    out["knee_rmse_offset_removed_deg"] = ms(knee0)
    for key in ("knee_vs_truth_trajectories_rmse_deg", "knee_vs_truth_trajectories_rmse_offset_removed_deg"):
        vals = [r[key] for r in rows if key in r]
        if vals:
            out[key] = ms(vals)
    out["analyze_frames_per_s"] = float(sum(r["n_frames"] for r in rows) / max(1e-9, sum(r["seconds"] for r in rows)))
    return out


def fmt_table(name: str, agg: dict[str, Any]) -> str:
    t = agg["table_I_pct_error"]

    def c(d: dict[str, Any], key: str = "mean", nd: int = 2) -> str:
        return "n/a" if not d.get("n") else f"{d[key]:.{nd}f}"

    lines = [f"== {name} ({agg['trials']} trials)",
             "  Table I, % error mean (SD) [n]:  " + "  ".join(
                 f"{k} {c(t[k])} ({c(t[k], 'sd')}) [{t[k].get('n', 0)}]" for k in ("step", "stride", "stance", "swing")),
             f"  step length MAE {c(agg['step_length_cm'], 'mae')} cm (at-HS alternative {c(agg['step_length_hs_cm'], 'mae')}),"
             f" stride length MAE {c(agg['stride_length_cm'], 'mae')} cm (at-HS {c(agg['stride_length_hs_cm'], 'mae')})",
             f"  HS MAE {c(agg['heel_strike_ms'], 'mae', 1)} ms (bias {c(agg['heel_strike_ms'], 'mean', 1)}),"
             f" TO MAE {c(agg['toe_off_ms'], 'mae', 1)} ms (bias {c(agg['toe_off_ms'], 'mean', 1)}),"
             f" within one 30 Hz frame: HS {agg['hs_within_one_frame_pct'] or 0:.0f} %, TO {agg['to_within_one_frame_pct'] or 0:.0f} %",
             f"  stance MAE {c(agg['stance_ms'], 'mae', 1)} ms ({c(agg['stance_pp'], 'mae', 2)} pp), swing MAE "
             f"{c(agg['swing_ms'], 'mae', 1)} ms; knee RMSE {c(agg['knee_rmse_deg'], 'mean', 1)} deg "
             f"(offset removed {c(agg['knee_rmse_offset_removed_deg'], 'mean', 1)})" + (
                 f"; against the same analysis of the truth trajectories (image stages' own error) "
                 f"{c(agg['knee_vs_truth_trajectories_rmse_deg'], 'mean', 1)} deg (offset removed "
                 f"{c(agg['knee_vs_truth_trajectories_rmse_offset_removed_deg'], 'mean', 1)})"
                 if "knee_vs_truth_trajectories_rmse_deg" in agg else ""),
             f"  stance error budget: opening heel strike {c(agg['stance_budget_ms']['opening_heel_strike'], 'mean', 1)} ms, "
             f"toe off {c(agg['stance_budget_ms']['toe_off'], 'mean', 1)} ms (mean, detected - truth)",
             "  ICC(2,1): " + ", ".join(f"{k} {v:.3f}" for k, v in agg["icc_2_1"].items() if v is not None),
             f"  event recall {agg['event_recall_pct'] or 0:.1f} % (observable, not in the first/last 50 ms: "
             f"{agg['event_recall_observable_pct'] or 0:.1f} %)" + (
                 f", precision {agg['event_precision_pct']:.1f} %, F1 {agg['event_f1_pct']:.1f} %"
                 if "event_f1_pct" in agg else (
                     " (force plates see only some contacts; F1 within the truth's complete runs, {trials} trials, "
                     "{n_truth} events: precision {event_precision_pct:.1f} %, recall {event_recall_pct:.1f} %, "
                     "F1 {event_f1_pct:.1f} %)".format(**agg["complete_runs"]) if "complete_runs" in agg
                     else " (F1 needs complete truth; force plates see only some contacts)")),
             f"  analyze speed {agg['analyze_frames_per_s']:.0f} frames/s (events + spatio-temporal, one core)"]
    return "\n".join(lines)


def run_realgait(rate_hz: float, methods: tuple[str, ...]) -> dict[str, Any]:
    rows: dict[str, list[dict[str, Any]]] = {m: [] for m in methods}
    for p in realgait_trials():
        try:
            markers, ev, native, knee = load_realgait(p, rate_hz)
        except Exception as exc:  # a trial the mapping cannot use is reported, not hidden
            print(f"  skip {p.parent.name}/{p.stem}: {type(exc).__name__}: {exc}", file=sys.stderr)
            continue
        if not ev:
            continue
        for m in methods:
            rows[m].append(evaluate(markers, ev, native, knee, p.stem, m, lengths_ok=p.stem not in NO_LENGTHS))
    return {m: {"aggregate": aggregate(r), "per_trial": r} for m, r in rows.items()}


def run_walker(n_subjects: int, n_trials: int, hemiparetic: bool, methods: tuple[str, ...]) -> dict[str, Any]:
    trials = walker_trials(n_subjects, n_trials, hemiparetic)
    rows: dict[str, list[dict[str, Any]]] = {m: [] for m in methods}
    for tr in trials:
        w = tr["walk"]
        h = {s: w["position_m"][:, (5 if s == "R" else 12), 0] for s in "LR"}
        native = {"time_s": w["time_s"], "heel_h": h, "t_first": 0.0, "t_last": float(w["time_s"][-1])}
        ref = (w["time_s"], w["knee_angle_deg"])
        markers = walker_markers_of(w)
        for m in methods:
            rows[m].append(evaluate(markers, w["events"], native, ref, tr["trial"], m, complete_truth=True))
    return {m: {"aggregate": aggregate(r), "per_trial": r} for m, r in rows.items()}


#: Real trials with heel markers and straight overground passes, rendered by the simulator (part d).
REAL_FOR_SIMULATION = ("opencap/subject4_walkingTS1", "opencap/subject4_walking4", "opencap/subject4_walkingTI1",
                       "opensim/rajagopal_motion_capture_walk", "c3dorg/s09_PlugInC3D", "c3dorg/s26_Capture0002",
                       "c3dorg/s06_newwalk", "ktk/c3d_sample_BTS")


def run_simulated(n_subjects: int, n_trials: int, pattern: str, duration_s: float = 6.0,
                  motions: tuple[str, ...] = ()) -> dict[str, Any] | None:
    """End to end from rendered frames (simulator source + pipelines/paper.yaml), and the same
    truth trajectories through analyze alone (error budget). ``motions``: render these realgait
    trials instead of a generated cohort. None when the simulator is absent."""
    try:
        from kinegait.stages.source.simulated import simulate_cohort, simulate_trial
    except ImportError:
        return None
    from kinegait.cohort import TrialInput
    from kinegait.runner import RunOptions, run_pipeline
    from kinegait.spec import load_pipeline

    with tempfile.TemporaryDirectory() as d:
        out = Path(d)
        t0 = time.perf_counter()
        lab_knee: dict[str, Any] = {}  # renders: the capture's own model-based knee reference, if any
        hip_kind: dict[str, str] = {}  # renders: what their HIP markers are (the capture's, kept by the simulator)
        if motions:
            inputs = []
            for name in motions:
                src = SHARED / f"{name}.npz"
                if not src.is_file():
                    continue
                tid = Path(name).name
                try:
                    simulate_trial(out / "sim" / f"{tid}.zarr", {"motion": str(src), "seed": 3}, trial_id=tid,
                                   overwrite=True)
                except Exception as exc:  # reported, not hidden
                    print(f"  cannot simulate {name}: {type(exc).__name__}: {exc}", file=sys.stderr)
                    continue
                inputs.append(TrialInput(str(out / "sim" / f"{tid}.zarr"), tid))
                _mk, _ev, src_native, lab_knee[tid] = load_realgait(src, 30.0)
                hip_kind[tid] = src_native["hip_marker"]
        else:
            inputs = simulate_cohort(out / "sim", n_subjects, n_trials, pattern=pattern, seed=7,
                                     duration_s=duration_s, static=False)
        render_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        res = run_pipeline(load_pipeline(REPO / "pipelines" / "paper.yaml"), inputs, RunOptions(out_dir=out / "run"))
        run_s = time.perf_counter() - t0
        per_node: dict[str, float] = {}
        for r in res.results:
            per_node[r.get("node", "?")] = per_node.get(r.get("node", "?"), 0.0) + float(r.get("seconds") or 0.0)
        e2e, budget = [], []
        n_frames = 0
        n_truth_all = 0
        for inp in inputs:
            st = TrialStore.open(inp.src)
            n_frames += st.n_frames
            tg = st.root["truth"]
            ev_all = list(tg.attrs["events"])
            pos = np.asarray(tg["marker_position_m"][...])
            t = (np.asarray(st.root["frames"]["timestamp_us"][...]) - int(st.root["frames"]["timestamp_us"][0])) / 1e6
            # only events the camera can see: the foot's heel inside the view for +-0.15 s around it
            vis = np.asarray(tg["visibility"][...])
            labels = list(tg.attrs["labels"])
            def in_view(e: dict, vis: np.ndarray = vis, t: np.ndarray = t, labels: list = labels) -> bool:
                return bool(observable_events([e], vis, labels, t))

            ev = observable_events(ev_all, vis, labels, t)
            n_truth_all += len(ev_all)
            axis = str(tg.attrs.get("walking_direction", "+X"))
            j = {s: list(tg.attrs["labels"]).index(f"{s}_HEE") for s in "LR"}
            h = {s: (1 if axis.startswith("+") else -1) * pos[:, j[s], 0] for s in "LR"}
            tid = inp.trial_id or Path(inp.src).stem
            # a render keeps the capture's hip markers (e.g. the ASIS): analysed as part (a) analyses the capture
            native = {"time_s": t, "heel_h": h, "t_first": 0.0, "t_last": float(t[-1]),
                      "hip_marker": hip_kind.get(tid, "trochanter")}
            if motions:
                # A render's truth knee_angle_deg is the 3-D angle of its placed markers, not the
                # sagittal flexion the method measures: compare with the capture's own reference,
                # as part (a) does, and with the same analysis of the render's truth trajectories.
                knee = lab_knee.get(tid)
            else:
                knee = (t, np.asarray(tg["knee_angle_deg"][...])) if "knee_angle_deg" in tg else None
            try:
                mk = st.read_product("fill", "markers", Markers)
            except Exception as exc:  # a failed trial is counted, not hidden
                print(f"  {tid}: no fill product ({exc})", file=sys.stderr)
                continue
            row = evaluate(mk, ev, native, knee, tid, "gradient", complete_truth=not motions, observable=in_view,
                           keep_knee=True)
            n = pos.shape[0]
            truth_m = Markers(labels=list(tg.attrs["labels"]), time_s=t, position_m=pos,
                              centroid_px=np.full((n, 14, 2), np.nan, np.float32), confidence=np.ones((n, 14), np.float32),
                              filled=np.zeros((n, 14), bool), valid=np.ones(n, bool), frame="camera",
                              vertical_axis="-Y", progression_axis=axis)
            brow = evaluate(truth_m, ev, native, knee, tid, "gradient", complete_truth=not motions,
                            observable=in_view, keep_knee=True)
            row.update(knee_errors(row.pop("_knee_angle"), knee_series(brow.pop("_knee_angle")), tid,
                                   prefix="knee_vs_truth_trajectories"))
            e2e.append(row)
            budget.append(brow)
    return {"pattern": pattern, "trials": len(inputs), "frames": n_frames, "render_s": render_s, "run_s": run_s,
            "truth_events_all": n_truth_all, "truth_events_in_view": sum(r["n_truth_events"] for r in e2e),
            "pipeline_frames_per_s": n_frames / run_s if run_s else None,
            "node_frames_per_s": {k: (n_frames / v if v else None) for k, v in per_node.items()},
            "failures": [{k: f.get(k) for k in ("trial", "node", "error")} for f in res.failures],
            "end_to_end": {"aggregate": aggregate(e2e), "per_trial": e2e},
            "truth_trajectories": {"aggregate": aggregate(budget), "per_trial": budget}}


def figures(results: dict[str, Any], out_dir: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    rg = results.get("realgait_30hz", {})
    if rg:
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
        for ax, kind in zip(axes, ("heel_strike", "toe_off"), strict=True):
            data = [[1000 * e for r in rg[m]["per_trial"] for e in r["event_errors_s"][kind]] for m in rg]
            ax.boxplot(data, tick_labels=list(rg), showfliers=True)
            ax.axhline(0, color="0.5", lw=0.8)
            ax.axhspan(-33.3, 33.3, color="0.9", zorder=0)
            ax.set_title(f"{kind.replace('_', ' ')} timing error, real trials at 30 Hz")
            ax.set_ylabel("detected - truth (ms)")
        p = out_dir / "accuracy_events.png"
        fig.savefig(p, dpi=110, bbox_inches="tight")
        plt.close(fig)
        paths.append(str(p))
        m0 = "gradient" if "gradient" in rg else next(iter(rg))
        fig, ax = plt.subplots(figsize=(5, 4))
        for kind, mk in (("steps", "o"), ("strides", "s")):
            tv = [x["truth"]["length_m"] for r in rg[m0]["per_trial"] for x in r[kind]
                  if x["truth"].get("length_m") is not None and x["est"].get("length_m") is not None]
            ev = [x["est"]["length_m"] for r in rg[m0]["per_trial"] for x in r[kind]
                  if x["truth"].get("length_m") is not None and x["est"].get("length_m") is not None]
            ax.plot(tv, ev, mk, label=kind, alpha=0.7)
        ax.plot([0.3, 1.6], [0.3, 1.6], color="0.5", lw=0.8)
        ax.set_xlabel("truth length (m)")
        ax.set_ylabel(f"estimated length (m), {m0}")
        ax.legend()
        ax.set_title("Step and stride length, real trials at 30 Hz")
        p = out_dir / "accuracy_lengths.png"
        fig.savefig(p, dpi=110, bbox_inches="tight")
        plt.close(fig)
        paths.append(str(p))
    return paths


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer walker trials")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "accuracy.json")
    ap.add_argument("--only-simulated", action="store_true", help="re-run only the end-to-end part, keep the rest of --out")
    ap.add_argument("--no-simulated", action="store_true",
                    help="re-run the real-motion and walker parts only (analyze alone), keep the end-to-end part of --out")
    ap.add_argument("--cohort", default=None, metavar="SxT",
                    help="simulated cohort size per pattern, subjects x trials (the method's design: 5x8; default 2x3)")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore", RuntimeWarning)
    results: dict[str, Any] = {"created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    t0 = time.perf_counter()
    if args.only_simulated:
        pass
    elif realgait_trials():
        results["realgait_30hz"] = run_realgait(30.0, METHODS)
        results["realgait_native"] = run_realgait(0.0, ("gradient", "zeni"))
    else:
        print(f"realgait data not found at {SHARED}: skipped", file=sys.stderr)
    n_s, n_t = (2, 2) if args.quick else (5, 8)
    if not args.only_simulated:
        results["walker_healthy_30hz"] = run_walker(n_s, n_t, False, METHODS)
        results["walker_hemiparetic_30hz"] = run_walker(n_s, n_t, True, METHODS)
    n_sim = (1, 2) if args.quick else (2, 3)
    if args.cohort:
        n_sim = tuple(int(x) for x in args.cohort.lower().split("x"))  # type: ignore[assignment]
    for pattern in () if args.no_simulated else ("healthy", "hemiparetic"):
        sim = run_simulated(*n_sim, pattern)
        if sim is None:
            print("simulator source not installed: end-to-end part skipped", file=sys.stderr)
            break
        results[f"simulated_{pattern}"] = sim
    if realgait_trials() and not args.no_simulated:
        sim = run_simulated(0, 0, "real", motions=REAL_FOR_SIMULATION[:4] if args.quick else REAL_FOR_SIMULATION)
        if sim is not None:
            results["simulated_realgait"] = sim
    results["seconds"] = time.perf_counter() - t0
    for key, res in results.items():
        if isinstance(res, dict) and key.startswith("simulated_"):
            for part in ("truth_trajectories", "end_to_end"):
                print(fmt_table(f"{key} / {part}", res[part]["aggregate"]))
            print(f"  end to end: {res['frames']} frames in {res['run_s']:.1f} s = {res['pipeline_frames_per_s']:.0f} "
                  f"frames/s (all nodes, 2 cores); per node frames/s: "
                  + ", ".join(f"{k} {v:.0f}" for k, v in res["node_frames_per_s"].items() if v) +
                  (f"; FAILURES {res['failures']}" if res["failures"] else ""))
        elif isinstance(res, dict):
            for m, r in res.items():
                print(fmt_table(f"{key} / {m}", r["aggregate"]))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    def slim_part(r: dict[str, Any]) -> dict[str, Any]:
        return {"aggregate": r["aggregate"], "per_trial": [
            {kk: vv for kk, vv in t.items() if kk not in ("strides", "steps")} for t in r["per_trial"]]}

    slim: dict[str, Any] = {}
    for k, v in results.items():
        if isinstance(v, dict) and k.startswith("simulated_"):
            slim[k] = {**{kk: vv for kk, vv in v.items() if kk not in ("end_to_end", "truth_trajectories")},
                       "end_to_end": slim_part(v["end_to_end"]), "truth_trajectories": slim_part(v["truth_trajectories"])}
        elif isinstance(v, dict):
            slim[k] = {m: slim_part(r) for m, r in v.items()}
        else:
            slim[k] = v
    if (args.only_simulated or args.no_simulated) and args.out.is_file():
        slim = {**json.loads(args.out.read_text()), **slim}
    args.out.write_text(json.dumps(slim, indent=1, default=float))
    for p in figures(results, args.out.parent):
        print("figure:", p)
    print(f"wrote {args.out} in {results['seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
