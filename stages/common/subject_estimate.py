"""Subject model from the walking trial itself: marker heights, segment lengths, foot triangle, midplane.

Step 3 of the subject-model labeller (:mod:`kinegait.stages.identify.subject_model`; paper,
Section II-C). The labeller needs the subject's marker heights above the floor, the segment
lengths D0 (shoulder-hip), D1 (hip-femur), D2 (femur-knee), the shank (knee-ankle) and the foot
triangle (ankle-heel, ankle-toe, heel-toe). Where no static trial measured them they are
estimated robustly from the walking trial's own candidates: the stature from a marker-height
template (:func:`fit_stature`), the upper-body marker heights from the modes of the candidate
heights (:func:`height_modes_to_labels`), the segment lengths and the foot triangle as medians
over the frames where the simple height / forward ordering of the near (right) side is
unambiguous (:func:`estimate_model`), and the sagittal midplane between the sides
(:func:`body_midline`). Dimensions given in ``TrialInfo.subject_model``
(:mod:`kinegait.stages.common.subject_dims`) override the estimates.

Units and frames: metres; floor coordinates (forward, w, h): forward along the walk (the floor
coordinate s times the walking direction), w lateral (away from the camera: the camera sees the
subject's right side), h up from the floor plane. Label indices within a side: 0-6 = SHO, HIP,
FEM, KNE, ANK, HEE, TOE (:data:`UPPER` = SHO..KNE). Version numbers in the docstrings are the
subject-model plugin's.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
from kinegait.stages.common.side_planes import theil_sen_slope

__all__ = [
    "DEFAULT_FOOT_M",
    "STATURE_FRACTIONS",
    "UPPER",
    "body_midline",
    "body_midline_drift",
    "estimate_heights",
    "estimate_model",
    "fit_stature",
    "heel_knee_distance",
    "height_modes_to_labels",
]

UPPER = (0, 1, 2, 3)  # SHO, HIP, FEM, KNE within a side

#: Marker heights as fractions of stature (Winter's anthropometry: acromion 0.818, greater
#: trochanter 0.52, mid-thigh 0.40, lateral epicondyle 0.285, lateral malleolus 0.039; heel and
#: 5th metatarsal markers near the floor).
STATURE_FRACTIONS = {0: 0.818, 1: 0.52, 2: 0.40, 3: 0.285, 4: 0.039, 5: 0.025, 6: 0.015}
DEFAULT_FOOT_M = {"AH": 0.07, "AT": 0.15, "HT": 0.21}  # at 1.75 m stature


def fit_stature(h_upper: np.ndarray, lo_m: float = 1.3, hi_m: float = 2.1, cap_m: float = 0.08,
                thigh_band_cost_m: float | None = 0.02, knee_support_frac: float = 0.1,
                knee_tol_m: float = 0.06) -> float:
    """Stature (m) whose marker-height template best explains upper-body candidate heights (m).

    Each height is charged its distance to the nearest template height, capped at ``cap_m``;
    marker types missing from the trial simply do not contribute, so the fit works when e.g. no
    shoulder marker is worn. The template is SHO, HIP and KNE (anatomical landmarks: acromion,
    greater trochanter, lateral epicondyle), and a thigh marker may sit anywhere between knee
    and hip at the cost ``thigh_band_cost_m`` (version 1.7: protocols put it mid-thigh, low on
    the thigh or on a wand; on a real Plug-in-Gait render the fixed FEM height of the template
    pulled the fit to 1.465 m for a 1.749 m subject, and the far ankle lost its label in 27 of 69
    frames). ``thigh_band_cost_m=None``: the thigh marker at its template height (version 1.6).
    A stature whose knee level (+-``knee_tol_m``) holds less than ``knee_support_frac`` of the
    heights is charged for the missing knee candidates (version 1.7; 0 = off): without a shoulder
    marker, hip markers read as shoulders and thigh markers as hips fitted a 1.90 m Plug-in-Gait
    subject at 1.30 m and labelled 73 % of the markers.
    """
    h = np.asarray(h_upper, np.float64)
    h = h[np.isfinite(h)]
    if h.size == 0:
        return 1.7
    grid = np.arange(lo_m, hi_m + 1e-9, 0.005)
    sample = h if h.size <= 4000 else np.random.default_rng(0).choice(h, 4000, replace=False)
    anchors = UPPER if thigh_band_cost_m is None else (0, 1, 3)
    exp = grid[:, None] * np.array([STATURE_FRACTIONS[j] for j in anchors])[None, :]  # (G, anchors)
    # (G, N) distance to the nearest anchor: an elementwise minimum over the few anchors (a min
    # reduction over a length-3 last axis costs ~10x more, the same values)
    d = np.abs(sample[None, :] - exp[:, :1])
    for a in range(1, exp.shape[1]):
        np.minimum(d, np.abs(sample[None, :] - exp[:, a:a + 1]), out=d)
    if thigh_band_cost_m is not None:
        knee, hip = grid[:, None] * STATURE_FRACTIONS[3], grid[:, None] * STATURE_FRACTIONS[1]
        in_band = (sample[None, :] > knee) & (sample[None, :] < hip)
        d = np.where(in_band, np.minimum(d, thigh_band_cost_m), d)
    cost = np.minimum(d, cap_m).sum(axis=1)
    if knee_support_frac > 0:
        # the method's marker set always has knee markers, the shoulder marker may be missing: a
        # stature whose knee level no candidates support is an alias (hip markers read as
        # shoulders, thigh markers as hips, at a short stature); charged as if the missing share
        # of knee candidates were each a cap away
        near_knee = np.abs(sample[None, :] - grid[:, None] * STATURE_FRACTIONS[3]) <= knee_tol_m
        missing = np.clip(knee_support_frac - near_knee.mean(axis=1), 0.0, None)
        cost = cost + missing * sample.size * cap_m / knee_support_frac
    return float(grid[int(np.argmin(cost))])


def height_modes_to_labels(h: np.ndarray, template: list[float], bin_m: float = 0.01, sigma_m: float = 0.02,
                           min_mass: float = 0.04) -> dict[int, float]:
    """Modes of the upper-body candidate heights (m), matched in order to SHO, HIP, FEM, KNE.

    Markers sit at protocol-dependent heights (a thigh marker may be mid-thigh or low), so the
    heights are taken from the data: the peaks of a smoothed height histogram holding at least
    ``min_mass`` of the candidates, assigned top-down to labels (order kept: the femur marker is
    always between hip and knee) minimising the distance to the stature ``template``.
    """
    h = np.asarray(h, np.float64)
    h = h[np.isfinite(h)]
    if h.size < 10:
        return {}
    edges = np.arange(h.min() - 3 * sigma_m, h.max() + 3 * sigma_m + bin_m, bin_m)
    hist, _ = np.histogram(h, edges)
    x = np.arange(-3 * sigma_m, 3 * sigma_m + 1e-9, bin_m)
    kern = np.exp(-0.5 * (x / sigma_m) ** 2)
    dens = np.convolve(hist, kern / kern.sum(), mode="same")
    centres = 0.5 * (edges[:-1] + edges[1:])
    peak = (dens[1:-1] > dens[:-2]) & (dens[1:-1] >= dens[2:])
    idx = np.flatnonzero(peak) + 1
    modes = []
    near_all = np.abs(h[None, :] - centres[idx][:, None]) < 2 * sigma_m  # (peaks, N), all peaks at once
    mass = near_all.mean(axis=1)
    for near, m in zip(near_all, mass.tolist(), strict=True):
        if m >= min_mass:
            modes.append((float(np.median(h[near])), m))
    if not modes:
        return {}
    modes = sorted(sorted(modes, key=lambda m: -m[1])[:4], key=lambda m: -m[0])  # heaviest 4, top-down
    best, best_cost = None, np.inf
    for combo in itertools.combinations(range(4), len(modes)):
        cost = sum(abs(m[0] - template[j]) for m, j in zip(modes, combo, strict=True))
        if cost < best_cost:
            best, best_cost = combo, cost
    return {UPPER[j]: m[0] for m, j in zip(modes, best, strict=True)} if best is not None else {}


def estimate_heights(fc: np.ndarray, ok: np.ndarray, right: np.ndarray, given: dict[str, Any] | None = None,
                     thigh_band_cost_m: float | None = 0.02, knee_support_frac: float = 0.1) -> dict[Any, float]:
    """Marker heights above the floor by label index 0-6 (m), plus ``"stature_m"``: the first half of
    :func:`estimate_model` (stature fit, height modes, given heights)."""
    given = given or {}
    h = fc[..., 2]
    up_ok = ok & (h > 0.25)
    stature = (float(given["height_m"]) if isinstance(given.get("height_m"), int | float)
               else fit_stature(h[up_ok], thigh_band_cost_m=thigh_band_cost_m, knee_support_frac=knee_support_frac))
    heights: dict[Any, float] = {j: STATURE_FRACTIONS[j] * stature for j in range(7)}
    for j, m in height_modes_to_labels(h[up_ok & right], [heights[j] for j in UPPER]).items():
        heights[j] = m
    for key, j in (("shoulder_height_m", 0), ("hip_height_m", 1), ("ankle_height_m", 4)):
        if isinstance(given.get(key), int | float):
            heights[j] = float(given[key])
    heights["stature_m"] = stature
    return heights


def estimate_model(fc: np.ndarray, ok: np.ndarray, right: np.ndarray, pos: np.ndarray | None = None,
                   given: dict[str, Any] | None = None, foot_knee_frac: float = 0.6,
                   thigh_band_cost_m: float | None = 0.02, knee_support_frac: float = 0.1) -> dict[str, Any]:
    """Robust subject model from the trial: marker heights, foot triangle, D0-D2, shank (m).

    ``fc`` (T, B, 3) floor coordinates (forward, w, h); ``right`` (T, B) side mask. The stature
    comes from ``given["height_m"]`` or from :func:`fit_stature` on the upper-body candidate
    heights; the marker heights from the modes of the candidate heights
    (:func:`height_modes_to_labels`), the template filling in labels never seen; given
    ``shoulder_height_m``, ``hip_height_m``, ``ankle_height_m`` override. Segment lengths and
    the foot triangle are medians over frames where the right side's assignment is unambiguous
    (sagittal plane, independent of the restored depth); D0, D1, D2 in ``given`` override.
    ``foot_max_m``, the height below which candidates are foot markers, lies ``foot_knee_frac``
    of the way from the highest foot marker to the knee.
    """
    given = given or {}
    h = fc[..., 2]
    heights = estimate_heights(fc, ok, right, given, thigh_band_cost_m, knee_support_frac)
    stature = heights.pop("stature_m")
    foot_max = 0.5 * (heights[3] + heights[4])
    samples_h: dict[int, list[float]] = {j: [] for j in (4, 5, 6)}
    samples_d: dict[str, list[float]] = {k: [] for k in ("D0", "D1", "D2", "AH", "AT", "HT", "KW", "KA", "KH")}
    exp_up = np.array([heights[j] for j in UPPER])
    # all frames at once: a label is assigned where exactly one upper candidate is within 8 cm
    # of its model height (two candidates for one label: ambiguous, skipped)
    t_n = ok.shape[0]
    rows = np.arange(t_n)
    sel = ok & right
    hh = np.where(sel, h, np.nan)
    up = sel & (hh >= foot_max)
    ft = sel & (hh < foot_max)
    err = np.abs(np.nan_to_num(hh, nan=1e6)[..., None] - exp_up)  # (T, B, 4)
    jbest = err.argmin(axis=-1)
    within = up & (np.take_along_axis(err, jbest[..., None], axis=-1)[..., 0] < 0.08)
    hit = within[..., None] & (jbest[..., None] == np.arange(4))  # (T, B, 4)
    unique = hit.sum(axis=1) == 1  # (T, 4)
    idx_up = hit.argmax(axis=1)  # (T, 4) candidate of each label where unique
    sg = fc[..., [0, 2]]  # sagittal plane: independent of the restored depth
    for (a, c), key in (((0, 1), "D0"), ((1, 2), "D1"), ((2, 3), "D2")):
        both = unique[:, a] & unique[:, c]
        dd = np.linalg.norm(sg[rows, idx_up[:, a]] - sg[rows, idx_up[:, c]], axis=-1)
        samples_d[key].extend(dd[both].tolist())
    samples_d["KW"].extend(fc[rows, idx_up[:, 3], 1][unique[:, 3]].tolist())
    good = ft.sum(axis=1) == 3
    n_good = int(good.sum())
    if n_good:
        tg = rows[good]
        order = np.argsort(np.where(ft[good], fc[good][..., 0], np.inf), axis=1)[:, :3]
        heel, ank, toe = order[:, 0], order[:, 1], order[:, 2]  # back, middle, front
        for j, b in zip((5, 4, 6), (heel, ank, toe), strict=True):
            samples_h[j].extend(h[tg, b].tolist())
        sa, shl, st = sg[tg, ank], sg[tg, heel], sg[tg, toe]
        samples_d["AH"].extend(np.linalg.norm(sa - shl, axis=-1).tolist())
        samples_d["AT"].extend(np.linalg.norm(sa - st, axis=-1).tolist())
        samples_d["HT"].extend(np.linalg.norm(shl - st, axis=-1).tolist())
        kn = unique[tg, 3]
        samples_d["KA"].extend(np.linalg.norm(sg[tg, idx_up[tg, 3]] - sa, axis=-1)[kn].tolist())
        samples_d["KH"].extend(np.linalg.norm(sg[tg, idx_up[tg, 3]] - shl, axis=-1)[kn].tolist())
    # the foot triangle needs enough frames with three right-foot markers (a marker set without
    # heel markers never has them; a few chance triples would give a wrong triangle)
    min_foot = 10
    for j, v in samples_h.items():
        if len(v) >= min_foot:  # 10th percentile: foot flat (swing lifts the markers)
            heights[j] = float(np.percentile(v, 10))
    dims = {k: (float(np.median(v)) if len(v) >= (min_foot if k in DEFAULT_FOOT_M else 3) else None)
            for k, v in samples_d.items()}
    scale = stature / 1.75
    for k, dflt in DEFAULT_FOOT_M.items():
        if dims[k] is None:
            dims[k] = dflt * scale
    for key, (a, c) in (("D0", (0, 1)), ("D1", (1, 2)), ("D2", (2, 3)), ("KA", (3, 4))):
        if dims[key] is None:
            dims[key] = abs(heights[a] - heights[c])
    if dims["KH"] is None:
        dims["KH"] = heel_knee_distance(dims)
    for k in ("D0", "D1", "D2"):
        if isinstance(given.get(k), int | float):
            dims[k] = float(given[k])
    # the feet / upper split: a swing foot's heel lifts to about half the knee height
    foot_max = foot_knee_frac * heights[3] + (1 - foot_knee_frac) * max(heights[4], heights[5], heights[6])
    knee_w = dims.pop("KW")
    return {"heights_m": heights, "foot_max_m": foot_max, "frames_used": n_good, "stature_m": stature,
            "knee_w_m": knee_w, **dims}


def heel_knee_distance(model: dict[str, Any]) -> float:
    """Sagittal knee-heel distance (m): the trial's measured ``KH``, else the heel ``AH`` behind and
    below the malleolus square to the shank ``KA`` (version 1.11)."""
    kh = model.get("KH")
    return float(kh) if kh else float(np.hypot(model["KA"], model["AH"]))


def body_midline_drift(fc: np.ndarray, ok: np.ndarray, near_group_m: float, offset_m: float,
                       max_points: int = 300) -> np.ndarray:
    """Lateral coordinate w (T,) of the sagittal midplane per frame, m (subject-model option
    ``midline_drift``, on by default since subject-model 1.29): the
    near group of :func:`body_midline` (the upper-body candidates within ``near_group_m`` of the
    10th percentile of w, over the trial) followed in time by a robust line (Theil-Sen slope of
    their (frame, w), thinned to ``max_points``; the intercept their median residual), plus
    ``offset_m``. A subject whose path crosses the walkway is off the trial's one midplane near
    the ends of the walk (a real walk drifted 0.08 m: at its exit the near hip marker lay on the
    constant midplane, and the labeller called it the far hip). A constant w where the near group
    has fewer than two distinct frames."""
    t_n = fc.shape[0]
    t_near, w_near = _near_group(fc, ok, near_group_m)
    if w_near.size == 0:
        return np.zeros(t_n)
    slope = theil_sen_slope(t_near.astype(np.float64), w_near, max_points)
    return float(np.median(w_near - slope * t_near)) + slope * np.arange(t_n, dtype=np.float64) + offset_m


def _near_group(fc: np.ndarray, ok: np.ndarray, near_group_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Frames and lateral w (m) of the near side's upper-body group over the trial: the candidates
    above 0.25 m within ``near_group_m`` of the 10th percentile of w (empty arrays without any)."""
    tt, bb = np.nonzero(ok & (fc[..., 2] > 0.25) & np.isfinite(fc[..., 1]))
    w = fc[tt, bb, 1]
    if w.size == 0:
        return tt, w
    near = w <= np.percentile(w, 10) + near_group_m
    return tt[near], w[near]


def body_midline(fc: np.ndarray, ok: np.ndarray, near_group_m: float, offset_m: float) -> float:
    """Lateral coordinate w of the sagittal midplane, m.

    The camera sees the subject's right side, whose markers are the nearest group of the upper
    body (h > 0.25 m): w_mid = median w of the candidates within ``near_group_m`` of the 10th
    percentile, plus ``offset_m`` (about half the pelvis width minus the marker offsets). Works
    whether or not left-side markers are visible (a two-cluster split would not).
    """
    _, w_near = _near_group(fc, ok, near_group_m)
    return float(np.median(w_near) + offset_m) if w_near.size else 0.0
