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
                       min_frames: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Far-side plane constraint (module docstring): the points of ``columns`` (markers of the far
    leg) whose lateral w lies over ``max_dev_m`` nearer the camera than their median w move along
    their ray onto w = median.

    ``position_m``: (T, M, 3) camera space, m (NaN = not found); returns a new array and the
    (T, M) mask of the points moved. The input is not modified.
    """
    pos = np.array(position_m, np.float64, copy=True)
    moved = np.zeros(pos.shape[:2], bool)
    if not columns or max_dev_m <= 0:
        return pos, moved
    sub = pos[:, columns]
    w_med = lateral_medians(sub, roi, min_frames)
    a = np.asarray(roi["lateral_axis"], np.float64)
    c_a = float(np.asarray(roi["centroid_m"], np.float64) @ a)
    with np.errstate(invalid="ignore", divide="ignore"):
        p_a = sub @ a  # w(lambda * p) = lambda * (p . a) - c . a along the ray through p
        lam = (w_med[None, :] + c_a) / p_a
        dev = np.abs(p_a - c_a - w_med[None, :])
        # lam > 1: the plane lies behind the measured point, i.e. the surface found is in front
        snap = np.isfinite(lam) & (dev > max_dev_m) & (lam > 1.0)
    sub = np.where(snap[..., None], sub * lam[..., None], sub)
    pos[:, columns] = sub
    moved[:, columns] = snap
    return pos, moved
