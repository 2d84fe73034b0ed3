"""Gait accuracy metrics of one trial: a GaitResult report against the trial's ground truth
(or against another report, the base variant of an ablation).

Plain functions over the gait.json report (:mod:`kinegait.gait_report`) and the agreed
``truth/`` layout (attrs ``events``, ``steps``, ``strides``; array ``knee_angle_deg`` (frame, 2)
columns L, R on the frame timestamps, or ``knee_ref_time_s`` / ``knee_ref_deg`` from motion
capture). Times are seconds from the first frame, lengths metres, angles degrees.

Event matching follows the usual gait-event validation protocol (e.g. Zeni 2008): each true
event is paired with the nearest detection of the same side and kind within a tolerance
(one-to-one, greedy); precision, recall and F1 count matched pairs. Spatio-temporal errors
compare trial means (measured - truth), so Bland-Altman plots show one point per trial.

:func:`gait_metrics` is the ``gait`` metric set of ``kinegait ablate`` (entry-point group
``kinegait.metrics``).
"""

from __future__ import annotations

import copy
import itertools
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

MATCH_TOL_S = 0.15


def match_events(det: list[dict], truth: list[dict], tol_s: float = MATCH_TOL_S) -> list[tuple[dict, dict | None]]:
    """Each truth event with the nearest unused detection of the same side and kind within ``tol_s`` (or None)."""
    out: list[tuple[dict, dict | None]] = []
    used: set[int] = set()
    for t in sorted(truth, key=lambda e: e["time_s"]):
        best, bi = None, None
        for i, d in enumerate(det):
            if i in used or d["side"] != t["side"] or d["kind"] != t["kind"]:
                continue
            dt = abs(d["time_s"] - t["time_s"])
            if dt <= tol_s and (best is None or dt < abs(best["time_s"] - t["time_s"])):
                best, bi = d, i
        if bi is not None:
            used.add(bi)
        out.append((t, best))
    return out


def event_scores(det: list[dict], truth: list[dict], tol_s: float = MATCH_TOL_S,
                 window_s: tuple[float, float] | None = None) -> dict[str, float | None]:
    """Precision, recall, F1 and mean absolute timing error (s) per kind of ``det`` against ``truth``.

    ``window_s`` limits the detections counted as false positives to the span the truth covers
    (a detector may find events the truth did not label near the ends of the recording).
    """
    pairs = match_events(det, truth, tol_s)
    tp = sum(1 for _, d in pairs if d is not None)
    if window_s is not None:
        a, b = window_s
        n_det = sum(1 for d in det if a - tol_s <= d["time_s"] <= b + tol_s)
    else:
        n_det = len(det)
    precision = tp / n_det if n_det else None
    recall = tp / len(truth) if truth else None
    f1 = (2 * tp / (n_det + len(truth))) if (n_det + len(truth)) else None
    out: dict[str, float | None] = {"precision": precision, "recall": recall, "f1": f1}
    for kind in ("heel_strike", "toe_off"):
        errs = [abs(d["time_s"] - t["time_s"]) for t, d in pairs if d is not None and t["kind"] == kind]
        out[f"{kind}_abs_error_s"] = float(np.mean(errs)) if errs else None
    return out


def strides_from_events(events: list[dict]) -> list[dict]:
    """Strides HS-TO-HS of each side (only where exactly one toe off lies between the heel strikes)."""
    out = []
    for s in "LR":
        hs = sorted(e["time_s"] for e in events if e["side"] == s and e["kind"] == "heel_strike")
        to = sorted(e["time_s"] for e in events if e["side"] == s and e["kind"] == "toe_off")
        for a, b in itertools.pairwise(hs):
            offs = [x for x in to if a < x < b]
            if len(offs) == 1 and 0.5 < b - a < 3.0:
                out.append({"side": s, "start_s": a, "end_s": b, "duration_s": b - a, "stance_s": offs[0] - a,
                            "swing_s": b - offs[0], "stance_pct": 100 * (offs[0] - a) / (b - a)})
    return out


def _mean(rows: list[dict], key: str) -> float | None:
    vals = [float(r[key]) for r in rows if r.get(key) is not None and np.isfinite(float(r[key]))]
    return float(np.mean(vals)) if vals else None


def _stance_pct(r: dict) -> float | None:
    if r.get("stance_pct") is not None:
        return float(r["stance_pct"])
    if r.get("stance_s") is not None and r.get("duration_s"):
        return 100 * float(r["stance_s"]) / float(r["duration_s"])
    return None


def spatiotemporal_means(steps: list[dict], strides: list[dict]) -> dict[str, float | None]:
    """Trial means: step and stride length (m), stride time (s), stance (% of the stride)."""
    st = [{**r, "stance_pct": _stance_pct(r), "duration_s": r.get("duration_s") or
           (r["end_s"] - r["start_s"] if r.get("end_s") is not None else None)} for r in strides]
    return {"step_length_m": _mean(steps, "length_m"), "stride_length_m": _mean(st, "length_m"),
            "stride_time_s": _mean(st, "duration_s"), "stance_pct": _mean(st, "stance_pct")}


def knee_rmse(report: dict, ref_time_s: np.ndarray, ref_deg: np.ndarray) -> float | None:
    """RMS difference (deg) of the report's knee angle (both sides) and a reference on its own time base."""
    kn = report.get("knee_angle") or {}
    t = np.asarray(kn.get("time_s") or [], float)
    if t.size == 0 or ref_time_s.size < 2:
        return None
    d = []
    for k, s in enumerate("LR"):
        est = np.array([np.nan if v is None else v for v in kn.get(s, [])], float)
        if est.size != t.size:
            continue
        ref = np.interp(t, ref_time_s, ref_deg[:, k], left=np.nan, right=np.nan)
        ok = np.isfinite(est) & np.isfinite(ref)
        d.append(est[ok] - ref[ok])
    dd = np.concatenate(d) if d else np.zeros(0)
    return float(np.sqrt(np.mean(dd**2))) if dd.size else None


def _knee_series(report: dict) -> tuple[np.ndarray, np.ndarray]:
    kn = report.get("knee_angle") or {}
    t = np.asarray(kn.get("time_s") or [], float)
    cols = [np.array([np.nan if v is None else v for v in kn.get(s, [])], float) for s in "LR"]
    if any(c.size != t.size for c in cols):
        return np.zeros(0), np.zeros((0, 2))
    return t, np.stack(cols, -1) if t.size else np.zeros((0, 2))


UNITS = {"step_length_m": "m", "stride_length_m": "m", "stride_time_s": "s", "stance_pct": "%"}


def compare_reports(rep: dict, ref_events: list[dict], ref_steps: list[dict], ref_strides: list[dict],
                    ref_knee: tuple[np.ndarray, np.ndarray] | None, reference: str,
                    tol_s: float = MATCH_TOL_S) -> list[dict[str, Any]]:
    """Metric rows of a gait report against reference events / steps / strides / knee curve.

    ``reference`` is ``truth`` (errors) or ``base`` (differences with the base variant).
    """
    rows: list[dict[str, Any]] = []
    if ref_events:
        times = [e["time_s"] for e in ref_events]
        sc = event_scores(rep.get("events", []), ref_events, tol_s, (min(times), max(times)))
        rows.append({"metric": "event_f1" if reference == "truth" else "event_agreement_f1", "value": sc["f1"],
                     "unit": "1"})
        rows.append({"metric": "event_recall" if reference == "truth" else "event_agreement_recall",
                     "value": sc["recall"], "unit": "1"})
        for kind, short in (("heel_strike", "hs"), ("toe_off", "to")):
            rows.append({"metric": f"{short}_timing_abs_{'error' if reference == 'truth' else 'diff'}_s",
                         "value": sc[f"{kind}_abs_error_s"], "unit": "s"})
    strides = ref_strides or strides_from_events(ref_events)
    mine = spatiotemporal_means(rep.get("steps", []), rep.get("strides", []))
    theirs = spatiotemporal_means(ref_steps, strides)
    for key, unit in UNITS.items():
        a, b = mine[key], theirs[key]
        if b is None:
            continue  # the reference has no such measure (e.g. mocap truth without lengths)
        stem = key.rsplit("_", 1)[0]
        what = "error" if reference == "truth" else "diff"
        rows.append({"metric": f"{stem}_abs_{what}_{unit if unit != '%' else 'pct'}",
                     "value": None if a is None else abs(a - b), "unit": unit, "measured": a, "expected": b})
    if ref_knee is not None:
        rows.append({"metric": "knee_rmse_deg" if reference == "truth" else "knee_rms_diff_deg",
                     "value": knee_rmse(rep, *ref_knee), "unit": "deg"})
    for r in rows:
        r["reference"] = reference
    return rows


#: A true event counts when its foot's heel marker is inside the camera view this long on both sides.
OBSERVABLE_MARGIN_S = 0.15


def observable_events(events: list[dict], visibility: np.ndarray, labels: list[str], time_s: np.ndarray,
                      margin_s: float = OBSERVABLE_MARGIN_S) -> list[dict]:
    """The true events a side-view camera can see: the event's heel marker (``<side>_HEE``) is not
    outside the view (visibility code 2) within ``margin_s`` of it. A simulated walk starts and
    ends outside the image; events there are in the truth but no detector could find them.
    ``visibility`` (frame, marker) codes, ``time_s`` (frame,) from the first frame."""
    vis = np.asarray(visibility)
    t = np.asarray(time_s, float)
    out = []
    for e in events:
        name = f"{e['side']}_HEE"
        if name not in labels:
            out.append(e)
            continue
        near = np.abs(t - e["time_s"]) <= margin_s
        if near.any() and np.all(vis[near, labels.index(name)] != 2):
            out.append(e)
    return out


#: truth_of results per process, most recently used last: an ablation measures every variant of
#: a trial against the same truth, whose zarr reads were most of a measurement's time
_TRUTH_CACHE: OrderedDict[tuple[Any, ...], dict[str, Any] | None] = OrderedDict()
_TRUTH_CACHE_SIZE = 64
_TRUTH_LOCK = threading.Lock()  # collect_metrics measures in threads
_TRUTH_FILES = (("truth",), ("truth", "visibility"), ("truth", "knee_angle_deg"), ("truth", "knee_ref_deg"),
                ("frames", "timestamp_us"))


def _truth_key(store: Any) -> tuple[Any, ...] | None:
    """The store's path and the identity (inode, size, modification time) of the metadata of every
    array :func:`truth_of` reads: a rewritten truth is a new key. None for a store without a path."""
    root = getattr(store, "path", None)
    if root is None:
        return None
    ids: list[tuple[int, int, int] | None] = []
    for parts in _TRUTH_FILES:
        try:
            st = Path(root).joinpath(*parts, "zarr.json").stat()
        except OSError:
            ids.append(None)
            continue
        ids.append((st.st_ino, st.st_size, st.st_mtime_ns))
    return (str(Path(root).resolve()), *ids)


def truth_of(store: Any) -> dict[str, Any] | None:
    """The truth of a trial store: events, steps, strides and a knee reference (time_s, deg), or None.

    Events are the observable ones (:func:`observable_events`) where the truth has marker
    visibility (simulated trials); ``events_all`` keeps every one. Results are cached per process
    (keyed by :func:`_truth_key`); each call returns its own copy.
    """
    key = _truth_key(store)
    if key is None:
        return _read_truth(store)
    with _TRUTH_LOCK:
        if key in _TRUTH_CACHE:
            _TRUTH_CACHE.move_to_end(key)
        else:
            _TRUTH_CACHE[key] = _read_truth(store)
            while len(_TRUTH_CACHE) > _TRUTH_CACHE_SIZE:
                _TRUTH_CACHE.popitem(last=False)
        return copy.deepcopy(_TRUTH_CACHE[key])


def _read_truth(store: Any) -> dict[str, Any] | None:
    if "truth" not in store.root:
        return None
    g = store.root["truth"]
    attrs = dict(g.attrs)
    events_all = list(attrs.get("events") or [])
    if not events_all:
        return None
    events = events_all
    ts = np.asarray(store.root["frames"]["timestamp_us"][...], np.int64) if "frames" in store.root else None
    if "visibility" in g and attrs.get("labels") and ts is not None and ts.size:
        vis = np.asarray(g["visibility"][...])
        if vis.shape[0] == ts.size:
            events = observable_events(events_all, vis, list(attrs["labels"]), (ts - ts[0]) / 1e6)
    knee = None
    if "knee_ref_deg" in g and "knee_ref_time_s" in g:
        knee = (np.asarray(g["knee_ref_time_s"][...], float), np.asarray(g["knee_ref_deg"][...], float))
    elif "knee_angle_deg" in g:
        kd = np.asarray(g["knee_angle_deg"][...], float)
        if ts is not None and ts.size == kd.shape[0] and ts.size:
            knee = ((ts - ts[0]) / 1e6, kd)
    steps = list(attrs.get("steps") or [])
    if steps and ts is not None and ts.size and "marker_position_m" in g and attrs.get("labels"):
        steps = footprint_steps(steps, np.asarray(g["marker_position_m"][...], float), list(attrs["labels"]),
                                (ts - ts[0]) / 1e6, str(attrs.get("walking_direction", "+X")))
    return {"events": events, "events_all": events_all, "steps": steps,
            "strides": list(attrs.get("strides") or []), "knee": knee}


def footprint_steps(steps: list[dict], position_m: np.ndarray, labels: list[str], time_s: np.ndarray,
                    walking_direction: str = "+X") -> list[dict]:
    """Truth steps with ``length_m`` as footprint distance: from the trailing heel where it landed
    (at its own heel strike, the step's start) to the leading heel at its heel strike (the end),
    along the walking axis (``walking_direction``, e.g. ``"+X"``, of ``position_m`` (frame,
    marker, xyz) m). That is what the method measures (flat-foot heel positions) and what
    ``benchmarks/accuracy.py`` compares with; the simulator's own ``length_m`` (the heels' distance
    at the leading heel strike, when the trailing heel has already risen) is kept as
    ``length_at_hs_m``. Steps whose heels are not known at those instants keep ``None``."""
    axis = "XYZ".index(walking_direction[-1].upper())
    sign = -1.0 if walking_direction.startswith("-") else 1.0
    out = []
    for st in steps:
        side = st["side"]
        other = "L" if side == "R" else "R"
        row = {**st, "length_at_hs_m": st.get("length_m"), "length_m": None}
        if f"{side}_HEE" in labels and f"{other}_HEE" in labels:
            lead = position_m[:, labels.index(f"{side}_HEE"), axis]
            trail = position_m[:, labels.index(f"{other}_HEE"), axis]
            a = np.interp(st["start_s"], time_s, trail, left=np.nan, right=np.nan)
            b = np.interp(st["end_s"], time_s, lead, left=np.nan, right=np.nan)
            if np.isfinite(a) and np.isfinite(b):
                row["length_m"] = float(sign * (b - a))
        out.append(row)
    return out


def _gait_report(store: Any, node: str) -> dict[str, Any]:
    """The report of ``node``'s ``gait`` output (a GaitResult)."""
    from kinegait.ablate_metrics import read_output
    from kinegait.artifacts import GaitResult

    out = read_output(store, node, "gait")
    if not isinstance(out, GaitResult):
        raise TypeError(f"node {node!r}: its gait output is a {type(out).__name__}, expected a GaitResult")
    return out.report


def gait_metrics(store: Any, nodes: dict[str, str], reference_nodes: dict[str, str] | None = None,
                 tol_s: float = MATCH_TOL_S) -> list[dict[str, Any]]:
    """The ``gait`` metric set: events (F1, recall, timing error), step/stride length, stride time,
    stance and knee angle errors against the trial's truth, or differences with the base variant's
    report when the trial has no truth. Needs a node producing a GaitResult (role ``gait``)."""
    if "gait" not in nodes:
        raise KeyError("the gait metric set needs a node producing a gait result (role 'gait')")
    rep = _gait_report(store, nodes["gait"])
    truth = truth_of(store)
    if truth is not None:
        return compare_reports(rep, truth["events"], truth["steps"], truth["strides"], truth["knee"], "truth", tol_s)
    if reference_nodes is None:
        return []
    base = _gait_report(store, reference_nodes["gait"])
    return compare_reports(rep, base.get("events", []), base.get("steps", []), base.get("strides", []),
                           _knee_series(base), "base", tol_s)
