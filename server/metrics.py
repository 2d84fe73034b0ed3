"""Per-visit measures derived from a gait report, for progress series and the viewer.

* walking speed (m/s): ``summary.speed_m_per_s``;
* step-length symmetry index (%): SI = (R - L) / (0.5 (R + L)) x 100 (Robinson et al. 1987),
  from ``summary.symmetry_index_pct`` when the analysis gave it, else from the per-side means,
  else from the steps;
* knee angle over the gait cycle (deg, 101 samples 0..100 % of the stride): mean and SD per side,
  from the dispatcher's ``cycle_knee`` when uploaded, else time-normalised from
  ``knee_angle`` and ``strides`` of the report;
* peak swing knee flexion (deg): the maximum of the side's mean cycle curve from toe off
  (the stride's mean stance %, 60 % when unknown) to the end of the cycle.
"""

from __future__ import annotations

from typing import Any

import numpy as np

CYCLE_SAMPLES = 101

#: Approximate healthy-adult knee flexion over the gait cycle (% cycle, mean deg, SD deg), read
#: from the typical curve shape (IC ~5 deg, loading peak ~18 deg at 15 %, ~5 deg at 40 %, swing
#: peak ~62 deg at ~72 %; Perry & Burnfield 2010, Winter 2009, Kadaba 1990) [approximate: for
#: display only, not a lab's own control data].
_NORM_KNOTS = np.array([
    [0, 5, 4.5], [6, 10, 5], [15, 18, 5.5], [28, 11, 5], [40, 5, 4.5], [50, 9, 5], [60, 36, 6],
    [66, 53, 6], [72, 62, 5.5], [80, 53, 6], [88, 30, 6.5], [95, 12, 5.5], [100, 5, 4.5]], float)


def normative_knee_band() -> dict[str, list[float]]:
    """{"pct": 0..100, "mean": deg, "sd": deg} on 101 samples."""
    pct = np.linspace(0, 100, CYCLE_SAMPLES)
    return {"pct": pct.tolist(), "mean": np.interp(pct, _NORM_KNOTS[:, 0], _NORM_KNOTS[:, 1]).round(2).tolist(),
            "sd": np.interp(pct, _NORM_KNOTS[:, 0], _NORM_KNOTS[:, 2]).round(2).tolist()}


def _num(x: Any) -> float | None:
    if isinstance(x, bool) or not isinstance(x, int | float):
        return None
    x = float(x)
    return x if np.isfinite(x) else None


def symmetry_index(left: float | None, right: float | None) -> float | None:
    """Robinson's SI in % (None when a side is missing or the mean is zero)."""
    if left is None or right is None or (left + right) == 0:
        return None
    return (right - left) / (0.5 * (right + left)) * 100.0


def step_length_si(report: dict[str, Any]) -> float | None:
    summary = report.get("summary") or {}
    si = _num((summary.get("symmetry_index_pct") or {}).get("step_length_m"))
    if si is not None:
        return si
    per = (summary.get("per_side") or {}).get("step_length_m") or {}
    left, right = _num((per.get("L") or {}).get("mean")), _num((per.get("R") or {}).get("mean"))
    if left is not None and right is not None:
        return symmetry_index(left, right)
    by_side: dict[str, list[float]] = {"L": [], "R": []}
    for st in report.get("steps") or []:
        v = _num(st.get("length_m"))
        if v is not None and st.get("side") in by_side:
            by_side[st["side"]].append(v)
    if by_side["L"] and by_side["R"]:
        return symmetry_index(float(np.mean(by_side["L"])), float(np.mean(by_side["R"])))
    return None


def cycle_knee_from_report(report: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Time-normalised knee angle per side: {side: {"mean": [101], "sd": [101], "n": strides}}."""
    ka = report.get("knee_angle") or {}
    t = np.asarray(ka.get("time_s") or [], float)
    out: dict[str, dict[str, Any]] = {}
    for side in ("L", "R"):
        vals = np.asarray([np.nan if v is None else v for v in (ka.get(side) or [])], float)
        curves = []
        if t.size >= 2 and vals.size == t.size:
            for s in report.get("strides") or []:
                if s.get("side") != side:
                    continue
                a, b = _num(s.get("start_s")), _num(s.get("end_s"))
                if a is None or b is None or b <= a or a < t[0] or b > t[-1]:
                    continue
                grid = np.linspace(a, b, CYCLE_SAMPLES)
                ok = np.isfinite(vals)
                if ok.sum() < 2:
                    continue
                curve = np.interp(grid, t[ok], vals[ok])
                # Samples inside a gap of the original series stay unknown.
                near = np.interp(grid, t, np.isfinite(vals).astype(float)) > 0.5
                curve[~near] = np.nan
                curves.append(curve)
        out[side] = _mean_sd(np.asarray(curves) if curves else np.zeros((0, CYCLE_SAMPLES)))
    return out


def cycle_knee_from_array(cycle_knee_deg: np.ndarray) -> dict[str, dict[str, Any]]:
    """The same summary from a GaitResult's ``cycle_knee_deg`` (side L/R, stride, 101)."""
    arr = np.asarray(cycle_knee_deg, float)
    return {side: _mean_sd(arr[i] if arr.ndim == 3 and arr.shape[0] > i else np.zeros((0, CYCLE_SAMPLES)))
            for i, side in enumerate(("L", "R"))}


def _mean_sd(curves: np.ndarray) -> dict[str, Any]:
    curves = curves[np.isfinite(curves).any(axis=1)] if curves.size else curves.reshape(0, CYCLE_SAMPLES)
    if curves.shape[0] == 0:
        return {"mean": [None] * CYCLE_SAMPLES, "sd": [None] * CYCLE_SAMPLES, "n": 0}
    ok = np.isfinite(curves)
    n = ok.sum(axis=0)
    filled = np.where(ok, curves, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = filled.sum(axis=0) / n
        # the sample SD (n - 1), null where fewer than two strides have a value: as the local
        # report's knee_cycle (spatiotemporal 3, nanstd ddof=1), so the viewer's band is report.html's
        sd = np.where(n >= 2, np.sqrt((np.where(ok, curves - mean, 0.0) ** 2).sum(axis=0) / np.maximum(n - 1, 1)),
                      np.nan)
    return {"mean": _json_list(mean), "sd": _json_list(sd), "n": int(curves.shape[0])}


def _json_list(a: np.ndarray) -> list[float | None]:
    """Rounded to 0.001 deg; NaN becomes None (JSON null)."""
    return [x if x == x else None for x in np.round(a, 3).tolist()]


def stance_pct(report: dict[str, Any], side: str) -> float:
    raw = [_num(s.get("stance_pct")) for s in report.get("strides") or [] if s.get("side") == side]
    vals = [v for v in raw if v is not None and 20 <= v <= 90]
    return float(np.mean(vals)) if vals else 60.0


def peak_swing_knee(report: dict[str, Any], cycle: dict[str, dict[str, Any]], side: str) -> float | None:
    mean = (cycle.get(side) or {}).get("mean") or []
    if len(mean) != CYCLE_SAMPLES:
        return None
    start = round(stance_pct(report, side))
    swing = [v for v in mean[start:] if v is not None]
    return round(max(swing), 3) if swing else None


def visit_measures(report: dict[str, Any], cycle: dict[str, dict[str, Any]]) -> dict[str, float | None]:
    return {
        "speed_m_per_s": _num((report.get("summary") or {}).get("speed_m_per_s")),
        "step_length_si_pct": step_length_si(report),
        "peak_swing_knee_L_deg": peak_swing_knee(report, cycle, "L"),
        "peak_swing_knee_R_deg": peak_swing_knee(report, cycle, "R"),
    }


def validate_cycle(cycle: Any) -> dict[str, dict[str, Any]] | None:
    """Check an uploaded ``cycle_knee``; raise ValueError naming the problem."""
    if cycle is None:
        return None
    if not isinstance(cycle, dict):
        raise ValueError("cycle_knee must be an object {L: {mean, sd, n}, R: ...}")
    out: dict[str, dict[str, Any]] = {}
    for side, block in cycle.items():
        if side not in ("L", "R") or not isinstance(block, dict):
            raise ValueError(f"cycle_knee: unexpected key {side!r} (expected L and R objects)")
        for key in ("mean", "sd"):
            arr = block.get(key)
            if not isinstance(arr, list) or len(arr) != CYCLE_SAMPLES or any(
                    v is not None and _num(v) is None for v in arr):
                raise ValueError(f"cycle_knee.{side}.{key} must be a list of {CYCLE_SAMPLES} numbers or nulls")
        n = block.get("n", 0)
        if not isinstance(n, int) or isinstance(n, bool) or n < 0:
            raise ValueError(f"cycle_knee.{side}.n must be a non-negative integer")
        out[side] = {"mean": block["mean"], "sd": block["sd"], "n": n}
    return out
