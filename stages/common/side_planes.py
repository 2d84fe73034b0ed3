"""Far-side plane constraint: markers of the leg away from the camera restored on the near leg.

The marker's own pixels carry no depth, so identify restores it from the surface around it
(paper, II-C). For the knee, ankle, heel and toe the rule is the nearest cluster, T0 = Min(D):
right for a marker on the camera-facing surface of its own limb, but where the far leg passes
behind the near one (every crossing of the legs in a sagittal view) the nearest surface around a
far-side marker is the *near* leg, one leg separation (W4-W7, 0.1-0.15 m) in front of it. The
pixel centroid is right; the point sits too near on the right ray.

In the floor frame (s along the walk, w lateral, h up; :func:`walkway.to_floor_coords`) a
marker's lateral coordinate w changes little over a straight walk (a few centimetres of sway and
swing-foot excursion), while these depth errors move it by the leg separation. So a far-side
point whose w lies more than ``max_dev_m`` nearer the camera than the marker's median w over the
trial is moved along its own viewing ray onto the plane w = median (the ray is kept: the
centroid is good). The rule is one-sided: a nearest-surface depth can only err towards the
camera (something in front), never behind, and a marker may move laterally away from the body
(circumduction of a hemiparetic swing leg) without being touched.

With ``drift`` (subject-model 1.16) the plane follows the path's lateral drift: per marker a line
in time, w = a_m + b t, with one Theil-Sen slope b for all the far leg's markers (the pairwise
slopes within each marker; robust to ~29 % outliers such as the points restored on the near leg)
and each marker's intercept a_m its median residual. A real walk that crossed the walkway by
0.19 m in 2.7 s (realgait s26) had its far ankle, correctly restored 6-9 cm nearer than the trial
median late in the walk, pushed back onto the median plane (6-10 cm too far; through the
perspective 3-5 cm off in the sagittal plane, the knee angle 5-10 deg off); another (s09, 7 cm)
kept a far knee restored 12 cm too near, on the near knee, as that was within 5 cm of the median.
(A running median over +-0.5-1.5 s did worse on these renders' far ankles and heels: a foot's
stance behind the near leg is a long run.)
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from kinegait.stages.common.walkway import to_floor_coords


def lateral_medians(position_m: np.ndarray, roi: dict[str, Any], min_frames: int) -> np.ndarray:
    """Median lateral floor coordinate w (m) per marker of ``position_m`` (T, M, 3) camera space;
    NaN for a marker found in fewer than ``min_frames`` frames."""
    w = to_floor_coords(roi, position_m)[..., 1]
    n = np.isfinite(w).sum(axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # markers never found: NaN, masked below
        med = np.nanmedian(w, axis=0)
    return np.where(n >= min_frames, med, np.nan)


def pair_slopes(t: np.ndarray, w: np.ndarray, max_points: int) -> np.ndarray:
    """All pairwise slopes dw / dt of one marker's samples (thinned evenly to ``max_points``)."""
    if t.size > max_points:
        pick = np.linspace(0, t.size - 1, max_points).round().astype(np.int64)
        t, w = t[pick], w[pick]
    i, j = np.triu_indices(t.size, k=1)
    dt = t[j] - t[i]
    ok = dt != 0
    return (w[j] - w[i])[ok] / dt[ok]


def theil_sen_slope(x: np.ndarray, y: np.ndarray, max_points: int = 300) -> float:
    """Median of the pairwise slopes (y units per x unit) of (x, y) samples (Theil-Sen: robust to
    29 % outliers); long series are thinned evenly to ``max_points`` first. 0 for fewer than two
    distinct x."""
    slopes = pair_slopes(x, y, max_points)
    return float(np.median(slopes)) if slopes.size else 0.0


def lateral_planes(position_m: np.ndarray, roi: dict[str, Any], min_frames: int, drift: bool = False,
                   max_points: int = 150) -> np.ndarray:
    """Each marker's lateral plane w (m) per frame, (T, M), from ``position_m`` (T, M, 3) camera
    space: its median w over the trial (``drift`` False, :func:`lateral_medians`), or the drifting
    line of the module docstring (one slope per frame for all the markers, each marker's intercept
    its median residual). NaN for a marker found in fewer than ``min_frames`` frames."""
    pos = np.asarray(position_m, np.float64)
    t_n, m_n = pos.shape[:2]
    if not drift:
        return np.broadcast_to(lateral_medians(pos, roi, min_frames), (t_n, m_n)).copy()
    w = to_floor_coords(roi, pos)[..., 1]
    frames = np.arange(t_n, dtype=np.float64)
    has = np.isfinite(w)
    cols = [m for m in range(m_n) if has[:, m].sum() >= min_frames]
    out = np.full((t_n, m_n), np.nan)
    if not cols:
        return out
    slopes = np.concatenate([pair_slopes(frames[has[:, m]], w[has[:, m], m], max_points) for m in cols])
    slope = float(np.median(slopes)) if slopes.size else 0.0
    for m in cols:
        out[:, m] = float(np.median(w[has[:, m], m] - slope * frames[has[:, m]])) + slope * frames
    return out


def far_side(position_m: np.ndarray, labels: list[str], parts: tuple[str, ...] = ("KNE", "ANK")) -> str | None:
    """``"L"`` or ``"R"``: the side whose ``parts`` markers lie farther from the camera (median
    distance over the trial), None when one side has none of them."""
    dist = np.linalg.norm(np.asarray(position_m, np.float64), axis=-1)
    med = {}
    for side in "LR":
        cols = [labels.index(f"{side}_{p}") for p in parts if f"{side}_{p}" in labels]
        vals = dist[:, cols][np.isfinite(dist[:, cols])] if cols else np.zeros(0)
        if vals.size == 0:
            return None
        med[side] = float(np.median(vals))
    return "L" if med["L"] > med["R"] else "R"


def snap_to_side_plane(position_m: np.ndarray, roi: dict[str, Any], columns: list[int], max_dev_m: float,
                       min_frames: int = 10, drift: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Far-side plane constraint (module docstring): the points of ``columns`` (markers of the far
    leg) whose lateral w lies over ``max_dev_m`` nearer the camera than their plane (median w, or
    with ``drift`` the leg's drifting line: :func:`lateral_planes`) move along their ray onto it.

    ``position_m``: (T, M, 3) camera space, m (NaN = not found); returns a new array and the
    (T, M) mask of the points moved. The input is not modified.
    """
    pos = np.array(position_m, np.float64, copy=True)
    moved = np.zeros(pos.shape[:2], bool)
    if not columns or max_dev_m <= 0:
        return pos, moved
    sub = pos[:, columns]
    snapped, snap = snap_onto_planes(sub, roi, lateral_planes(sub, roi, min_frames, drift), max_dev_m)
    pos[:, columns] = snapped
    moved[:, columns] = snap
    return pos, moved


def snap_onto_planes(points_m: np.ndarray, roi: dict[str, Any], w_ref: np.ndarray,
                     max_dev_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The points (T, K, 3) camera space whose lateral w lies over ``max_dev_m`` nearer the camera
    than their plane ``w_ref`` (T, K), m, moved along their ray onto it (one-sided: a point beyond
    its plane stays). Returns the new points and the (T, K) mask of those moved."""
    a = np.asarray(roi["lateral_axis"], np.float64)
    c_a = float(np.asarray(roi["centroid_m"], np.float64) @ a)
    sub = np.asarray(points_m, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        p_a = sub @ a  # w(lambda * p) = lambda * (p . a) - c . a along the ray through p
        lam = (w_ref + c_a) / p_a
        dev = np.abs(p_a - c_a - w_ref)
        # lam > 1: the plane lies behind the measured point, i.e. the surface found is in front
        snap = np.isfinite(lam) & (dev > max_dev_m) & (lam > 1.0)
    return np.where(snap[..., None], sub * lam[..., None], sub), snap


def snap_far_shoulder(position_m: np.ndarray, roi: dict[str, Any], far_col: int, near_col: int,
                      separation_m: float, max_dev_m: float, min_frames: int = 10,
                      drift: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Far shoulder plane (subject-model 1.27): the far-side shoulder marker (column ``far_col``)
    moves along its ray onto the near shoulder's lateral plane (:func:`lateral_planes` of column
    ``near_col``) plus ``separation_m`` where it lies over ``max_dev_m`` nearer the camera.

    A far shoulder seen past the trunk has the trunk in front of it in every frame of its depth
    window, so the near rule restores it on the trunk's surface (0.19-0.28 m too near in every frame
    of the simulated and real-walk renders) and its own median gives :func:`snap_to_side_plane` no
    plane to go back to; its true depth is not observed from the side. The near shoulder is seen
    well, and the left-right separation of the acromion markers is a subject dimension (given, or a
    typical adult value). Returns a new (T, M, 3) array and the (T, M) mask of the points moved; the
    input is not modified."""
    pos = np.array(position_m, np.float64, copy=True)
    moved = np.zeros(pos.shape[:2], bool)
    if separation_m <= 0 or max_dev_m <= 0:
        return pos, moved
    plane = lateral_planes(pos[:, [near_col]], roi, min_frames, drift)[:, 0] + separation_m
    snapped, snap = snap_onto_planes(pos[:, [far_col]], roi, plane[:, None], max_dev_m)
    pos[:, far_col] = snapped[:, 0]
    moved[:, far_col] = snap[:, 0]
    return pos, moved


def running_lateral_median(position_m: np.ndarray, roi: dict[str, Any], time_s: np.ndarray, half_window_s: float,
                           min_samples: int = 3) -> np.ndarray:
    """Each point's local lateral plane w (m), (T, M): the median of its marker's lateral floor
    coordinate w over the frames within +-``half_window_s`` (as whole frames: the median frame
    interval of ``time_s``, s), where at least ``min_samples`` of them found the marker; NaN where
    the point itself is not found or has fewer samples around it.

    A marker's w changes slowly in a sagittal walk (sway, a swing foot's excursion: centimetres
    over a stance or swing), while the depth restored from the surface around it jitters from frame
    to frame (the window's content changes as the foot lands, rolls and leaves): the running median
    keeps the slow change and drops the jitter, including runs of up to ``half_window`` frames.
    """
    w = to_floor_coords(roi, np.asarray(position_m, np.float64))[..., 1]
    t = np.asarray(time_s, np.float64)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    if not (dt > 0 and half_window_s > 0):
        return np.where(np.isfinite(w), w, np.nan)
    k = int(np.floor(half_window_s / dt + 0.5))
    if k < 1:
        return np.where(np.isfinite(w), w, np.nan)
    pad = np.full((k, *w.shape[1:]), np.nan)
    win = np.lib.stride_tricks.sliding_window_view(np.concatenate([pad, w, pad]), 2 * k + 1, axis=0)  # (T, M, 2k+1)
    n = np.isfinite(win).sum(axis=-1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # windows without a sample: NaN, masked below
        med = np.nanmedian(win, axis=-1)
    return np.where((n >= min_samples) & np.isfinite(w), med, np.nan)


def onto_lateral_planes(points_m: np.ndarray, roi: dict[str, Any], w_ref: np.ndarray,
                        min_dev_m: float = 0.0) -> np.ndarray:
    """The points (T, K, 3) camera space, m, moved along their own viewing ray onto the lateral
    planes ``w_ref`` (T, K), m (both ways, unlike :func:`snap_onto_planes`), where they lie more
    than ``min_dev_m`` off them (0: every point); a point without a plane (NaN) or whose ray is
    parallel to it stays. The pixel centroid, i.e. the ray, is kept: only the distance along it
    changes. Returns a new array."""
    a = np.asarray(roi["lateral_axis"], np.float64)
    c_a = float(np.asarray(roi["centroid_m"], np.float64) @ a)
    sub = np.asarray(points_m, np.float64)
    ref = np.asarray(w_ref, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        p_a = sub @ a
        lam = (ref + c_a) / p_a  # w(lam * p) = lam * (p . a) - c . a
        move = np.isfinite(lam) & (lam > 0) & (np.abs(p_a - c_a - ref) > min_dev_m)
    return np.where(move[..., None], sub * lam[..., None], sub)
