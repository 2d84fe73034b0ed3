"""Sagittal-plane helpers shared by the fill and analyze stages.

Marker trajectories arrive in the frame named by ``Markers.frame`` (``camera``: X right, Y down,
Z forward; ``lab``: the motion-capture lab frame). ``Markers.vertical_axis`` and
``Markers.progression_axis`` (signed axis names such as ``"-Y"`` or ``"+X"``) say which axis
points up and which one points in the walking direction. Every function here works on the two
*sagittal* coordinates derived from them:

* ``h``: horizontal position along the walking direction, metres (increases as the subject walks);
* ``v``: vertical position, metres (up positive).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

#: The method's 14 markers, in array order (shoulder, greater trochanter, mid-thigh, lateral
#: epicondyle, lateral malleolus, heel, 5th metatarsal head; right then left): the one definition, which
#: the identify plugins' labels, the motion-capture mapping and the synthetic trials use.
MODEL_LABELS: tuple[str, ...] = (
    "R_SHO", "R_HIP", "R_FEM", "R_KNE", "R_ANK", "R_HEE", "R_TOE",
    "L_SHO", "L_HIP", "L_FEM", "L_KNE", "L_ANK", "L_HEE", "L_TOE",
)
SIDES: tuple[str, str] = ("L", "R")

_AXES = {"X": 0, "Y": 1, "Z": 2}


def parse_axis(spec: str) -> tuple[int, float]:
    """``"-Y"`` / ``"Y-"`` / ``"+x"`` -> (axis index, sign)."""
    s = spec.strip().upper()
    sign = -1.0 if "-" in s else 1.0
    letters = s.replace("+", "").replace("-", "")
    if letters not in _AXES:
        raise ValueError(f"invalid signed axis {spec!r}; expected one of +X, -X, +Y, -Y, +Z, -Z")
    return _AXES[letters], sign


def lateral_axis(vertical_axis: str, progression_axis: str) -> int:
    """Index of the axis that is neither vertical nor along the walking direction."""
    iv, _ = parse_axis(vertical_axis)
    ip, _ = parse_axis(progression_axis)
    if iv == ip:
        raise ValueError(f"vertical axis {vertical_axis!r} and progression axis {progression_axis!r} coincide")
    return ({0, 1, 2} - {iv, ip}).pop()


def sagittal(position_m: np.ndarray, vertical_axis: str, progression_axis: str) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal (walking direction) and vertical (up) coordinates, metres, of ``(..., 3)`` positions."""
    iv, sv = parse_axis(vertical_axis)
    ip, sp = parse_axis(progression_axis)
    pos = np.asarray(position_m, dtype=np.float64)
    return sp * pos[..., ip], sv * pos[..., iv]


def label_index(labels: list[str] | tuple[str, ...], name: str) -> int | None:
    try:
        return list(labels).index(name)
    except ValueError:
        return None


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Half-open index ranges [a, b) of consecutive True values of a 1-D boolean mask."""
    m = np.asarray(mask, dtype=bool).astype(np.int8)
    if m.size == 0:
        return []
    d = np.diff(np.concatenate([[0], m, [0]]))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1)
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


# ---------------------------------------------------------------------------------- resampling
@dataclass(frozen=True)
class Resampled:
    """Trajectories on a uniform time grid.

    ``time_s`` (N,), ``position_m`` (N, M, 3) NaN where no data, ``filled`` (N, M) True where
    the nearest original sample was a filled one, ``valid`` (N,) frame validity (nearest sample).
    """

    time_s: np.ndarray
    position_m: np.ndarray
    filled: np.ndarray
    valid: np.ndarray
    rate_hz: float


def resample_uniform(time_s: np.ndarray, position_m: np.ndarray, filled: np.ndarray, valid: np.ndarray,
                     rate_hz: float = 100.0, max_gap_s: float = 0.3) -> Resampled:
    """Resample marker trajectories to ``rate_hz`` on the recording's real timestamps (paper, II-D).

    Each marker is interpolated with a cubic spline inside each run of valid samples. A run
    is split wherever consecutive timestamps are more than ``max_gap_s`` apart (dropped
    frames are real time gaps; long ones are not bridged). Grid points outside every run are NaN.
    """
    t = np.asarray(time_s, dtype=np.float64)
    pos = np.asarray(position_m, dtype=np.float64)
    n, m = pos.shape[0], pos.shape[1]
    if n == 0:
        return Resampled(np.zeros(0), np.zeros((0, m, 3)), np.zeros((0, m), bool), np.zeros(0, bool), rate_hz)
    if np.any(np.diff(t) <= 0):
        bad = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
        raise ValueError(f"timestamps must increase strictly; frame {bad} has t={t[bad]:.6f} s after {t[bad - 1]:.6f} s")
    dt = 1.0 / rate_hz
    grid = t[0] + np.arange(int(np.floor((t[-1] - t[0]) / dt + 1e-9)) + 1) * dt
    out = np.full((grid.size, m, 3), np.nan)
    # markers sharing a run (usually all of them, once filled) are interpolated together: one
    # spline of (samples, markers, 3) instead of one per marker, the same values
    by_run: dict[tuple[int, int], list[int]] = {}
    for j in range(m):
        ok = np.all(np.isfinite(pos[:, j]), axis=1)
        for a, b in runs(ok):
            # split the run where the time step is too long to bridge
            cuts = np.flatnonzero(np.diff(t[a:b]) > max_gap_s) + a + 1
            for a2, b2 in zip(np.r_[a, cuts], np.r_[cuts, b], strict=True):
                by_run.setdefault((int(a2), int(b2)), []).append(j)
    for (a2, b2), js in by_run.items():
        tt = t[a2:b2]
        sel = np.flatnonzero((grid >= tt[0] - 1e-9) & (grid <= tt[-1] + 1e-9))
        if not sel.size:
            continue
        y = pos[a2:b2][:, js]
        if b2 - a2 >= 4:
            out[sel[:, None], js] = CubicSpline(tt, y, axis=0)(grid[sel])
        elif b2 - a2 >= 2:
            w = np.interp(grid[sel], tt, np.arange(tt.size, dtype=np.float64))  # fractional sample index
            i0 = np.minimum(np.floor(w).astype(int), tt.size - 2)
            f = (w - i0)[:, None, None]
            out[sel[:, None], js] = y[i0] * (1.0 - f) + y[i0 + 1] * f
        else:
            out[sel[:, None], js] = y[0]
    near = np.clip(np.searchsorted(t, grid), 0, n - 1)
    prev = np.clip(near - 1, 0, n - 1)
    near = np.where(np.abs(t[prev] - grid) < np.abs(t[near] - grid), prev, near)
    return Resampled(grid, out, np.asarray(filled, bool)[near], np.asarray(valid, bool)[near], rate_hz)


# ---------------------------------------------------------------------------------- knee angle
def knee_angle_deg(hip: np.ndarray, knee: np.ndarray, ankle: np.ndarray, vertical_axis: str,
                   progression_axis: str) -> np.ndarray:
    """Relative knee angle, degrees, 0 = straight leg, flexion positive (paper, II-D).

    The angle between the thigh (hip -> knee) and the shank (knee -> ankle) projected on the
    sagittal plane: theta = phi_thigh - phi_shank, with phi a segment's forward tilt from the
    downward vertical. Hyper-extension gives negative values. NaN where a marker is missing.
    """
    hh, hv = sagittal(hip, vertical_axis, progression_axis)
    kh, kv = sagittal(knee, vertical_axis, progression_axis)
    ah, av = sagittal(ankle, vertical_axis, progression_axis)
    phi_thigh = np.arctan2(kh - hh, -(kv - hv))
    phi_shank = np.arctan2(ah - kh, -(av - kv))
    d = np.degrees(phi_thigh - phi_shank)
    return (d + 180.0) % 360.0 - 180.0


# ---------------------------------------------------------------------------------- sub-frame
def parabolic_vertex(y: np.ndarray, i: int) -> float:
    """Sub-sample position of the extremum at index ``i`` (3-point parabola fit); ``i`` if not fittable."""
    if i <= 0 or i >= len(y) - 1:
        return float(i)
    y0, y1, y2 = y[i - 1], y[i], y[i + 1]
    den = y0 - 2.0 * y1 + y2
    if not np.all(np.isfinite([y0, y1, y2])) or den == 0:
        return float(i)
    off = 0.5 * (y0 - y2) / den
    return float(i + np.clip(off, -0.5, 0.5))


def crossing(y: np.ndarray, i: int, level: float) -> float:
    """Sub-sample position where ``y`` crosses ``level`` between samples ``i`` and ``i + 1``."""
    if i < 0 or i >= len(y) - 1:
        return float(max(0, min(i, len(y) - 1)))
    a, b = y[i] - level, y[i + 1] - level
    if not (np.isfinite(a) and np.isfinite(b)) or a == b:
        return float(i)
    return float(i + np.clip(a / (a - b), 0.0, 1.0))


def index_to_time(time_s: np.ndarray, x: float) -> float:
    """Time at fractional sample index ``x`` of a (uniform or not) time axis."""
    return float(np.interp(x, np.arange(len(time_s)), time_s))


def fill_short_nans(y: np.ndarray, max_len: int) -> np.ndarray:
    """Linearly bridge interior NaN runs of at most ``max_len`` samples (for derivatives only)."""
    y = np.array(y, dtype=np.float64, copy=True)
    ok = np.isfinite(y)
    if ok.sum() < 2:
        return y
    idx = np.arange(len(y))
    for a, b in runs(~ok):
        if a > 0 and b < len(y) and b - a <= max_len:
            y[a:b] = np.interp(idx[a:b], idx[ok], y[ok])
    return y
