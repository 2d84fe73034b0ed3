"""Helpers shared by the gait-event detectors (analyze plugins ``events-*``).

Every detector is a plain function ``detect(trial: SagittalTrial, **params) -> list[dict]``
returning ``{side, kind, time_s}`` dicts (seconds from the first frame), sorted by time.
"""

from __future__ import annotations

import numpy as np
from kinegait.stages.common.sagittal import fill_short_nans, index_to_time, parabolic_vertex, runs
from scipy.signal import find_peaks

from kinegait.artifacts import GaitEvent, GaitEvents


def peak_times(time_s: np.ndarray, y: np.ndarray, prominence: float, min_distance_s: float,
               rate_hz: float, refine: bool = True) -> list[float]:
    """Times of the local maxima of ``y`` (scipy find_peaks), refined by a 3-point parabola.

    Short NaN runs (<= 50 ms) are bridged linearly first; peaks touching remaining NaN are dropped.
    """
    yy = fill_short_nans(y, max(1, round(0.05 * rate_hz)))
    ok = np.isfinite(yy)
    if ok.sum() < 3:
        return []
    z = np.where(ok, yy, np.nanmin(yy[ok]) - 1e3)
    idx, _ = find_peaks(z, prominence=prominence, distance=max(1, round(min_distance_s * rate_hz)))
    out = []
    for i in idx:
        if not (ok[i - 1] and ok[i + 1]):
            continue
        x = parabolic_vertex(yy, int(i)) if refine else float(i)
        out.append(index_to_time(time_s, x))
    return out


#: Default edge guard of the detectors, in the recording's frames (see ``bracketed``).
EDGE_GUARD_FRAMES = 1.5


def bracketed(times: list[float], time_s: np.ndarray, y: np.ndarray, before_s: float,
              after_s: float | None = None) -> list[float]:
    """The event ``times`` (s) with at least ``before_s`` of finite samples of the signal ``y``
    they were located on (sampled at ``time_s``) before them and ``after_s`` (default
    ``before_s``) after them, within one run of data.

    An event within the guard of the first / last sample of the data, or of a gap, is not
    bracketed by data: the recording (or the marker) starts or stops there, so the extremum or
    threshold crossing found there may be the edge itself or the spline's end effect (a heel
    strike "found" 20 ms into a recording that starts in mid-stance), and its time cannot be
    located. Both guards 0 keep every event (the detectors' earlier versions).
    """
    after_s = before_s if after_s is None else after_s
    if (before_s <= 0 and after_s <= 0) or not times:
        return list(times)
    spans = [(float(time_s[a]), float(time_s[b - 1])) for a, b in runs(np.isfinite(y))]
    eps = 1e-9
    return [t for t in times if any(t0 + before_s - eps <= t <= t1 - after_s + eps for t0, t1 in spans)]


def as_events(items: list[dict], method: str) -> GaitEvents:
    items = sorted(items, key=lambda e: e["time_s"])
    return GaitEvents(events=[GaitEvent(side=e["side"], kind=e["kind"], time_s=float(e["time_s"])) for e in items],
                      method=method)


def make(side: str, kind: str, times: list[float]) -> list[dict]:
    return [{"side": side, "kind": kind, "time_s": float(t)} for t in times]


def clean_alternation(events: list[dict], min_separation_s: float = 0.1) -> list[dict]:
    """Per side, keep events that alternate HS, TO, HS ...; of two same-kind events in a row
    the later HS / earlier TO is dropped only when closer than ``min_separation_s`` (duplicates)."""
    out: list[dict] = []
    for side in ("L", "R"):
        seq = sorted((e for e in events if e["side"] == side), key=lambda e: e["time_s"])
        kept: list[dict] = []
        for e in seq:
            if kept and kept[-1]["kind"] == e["kind"] and e["time_s"] - kept[-1]["time_s"] < min_separation_s:
                continue
            kept.append(e)
        out.extend(kept)
    return sorted(out, key=lambda e: e["time_s"])
