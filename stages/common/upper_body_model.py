"""Upper-body model of the subject-model labeller: shoulder, hip, femur and knee labels (step 4).

Paper, Section II-C: the candidates above the feet are labelled SHO, HIP, FEM, KNE of each side
by the model heights of those markers above the floor and validated with the sagittal segment
lengths D0 (shoulder-hip), D1 (hip-femur), D2 (femur-knee).

* :func:`label_upper`: one side's candidates by height alone (gated assignment; Config
  ``upper_labelling`` "per-side");
* :func:`label_upper_joint` / :func:`label_upper_joint_batch`: both sides jointly, every injective
  label combination scored by height, a soft lateral side term and the segment lengths (the
  plugin's default, ``upper_labelling`` "joint");
* :func:`far_plane_heights`: the candidates' heights on their rays at the far shoulder's lateral
  plane (version 1.17), for the far shoulder label's height term;
* :func:`validate_distances`: the D0-D2 check of the labels' 3-D distances (confidence halved).

Units and frames: metres; floor coordinates (forward, w, h) as in
:mod:`kinegait.stages.common.subject_estimate` (w lateral, away from the camera: the camera sees the
right side; h up). ``model`` is :func:`~kinegait.stages.common.subject_estimate.estimate_model`'s
dict. Version numbers are the subject-model plugin's (:mod:`kinegait.stages.identify.subject_model`).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np
from kinegait.stages.common.label_costs import pair_misfit, sum_columns
from kinegait.stages.common.subject_estimate import UPPER
from scipy.optimize import linear_sum_assignment

__all__ = [
    "FAR_SHOULDER",
    "far_plane_heights",
    "label_upper",
    "label_upper_joint",
    "label_upper_joint_batch",
    "validate_distances",
]

#: joint upper-body labels (label_upper_joint_batch: 0-3 right, 4-7 left) whose height is judged up to the far
#: side's shoulder plane (version 1.17): the far shoulder, seen past the trunk in front of it (the far hip is
#: labelled on the ring median, and no development trial had it detected)
FAR_SHOULDER = [4]


def label_upper(h: np.ndarray, heights: dict[int, float], gate_m: float) -> list[int]:
    """Assign candidates (heights h (k,)) of one side to SHO, HIP, FEM, KNE: label per candidate (-1 = none)."""
    k = len(h)
    if k == 0:
        return []
    exp = np.array([heights[j] for j in UPPER])
    cost = np.abs(h[:, None] - exp[None, :])
    big = np.concatenate([cost, np.full((k, k), gate_m)], axis=1)  # "none" columns
    rows, cols = linear_sum_assignment(big)
    out = [-1] * k
    for r, c in zip(rows, cols, strict=True):
        if c < len(UPPER):
            out[r] = UPPER[c]
    return out


@lru_cache(maxsize=1024)
def _injective_combos(options: tuple[tuple[int, ...], ...]) -> dict[str, np.ndarray]:
    """All label combinations (M, k) picking one option per candidate, no label twice (-1 = none),
    with the index tables the cost needs (label -> candidate, k = unused). Cached: callers only read."""
    k = len(options)
    grid = np.stack(np.meshgrid(*[np.asarray(o) for o in options], indexing="ij"), axis=-1).reshape(-1, k)
    keep = np.ones(len(grid), bool)
    for i in range(k):
        for j in range(i + 1, k):
            keep &= (grid[:, i] != grid[:, j]) | (grid[:, i] < 0)
    combos = grid[keep]
    inv = np.full((len(combos), 8), k)
    rows = np.repeat(np.arange(len(combos)), k)
    flat = combos.reshape(-1)
    sel = flat >= 0
    inv[rows[sel], flat[sel]] = np.tile(np.arange(k), len(combos))[sel]
    pairs = []
    for base in (0, 4):
        for a, b, key in ((0, 1, "D0"), (1, 2, "D1"), (2, 3, "D2")):
            ia, ib = inv[:, base + a], inv[:, base + b]
            pairs.append((key, ia, ib, (ia < k) & (ib < k)))
    # flat (k, M) index of each candidate's label (option -1 = column 0) in a (F, k, 9) table, and of
    # each pair's candidates (k = unused) in a (F, k + 1, k + 1) table
    cols = np.arange(k)[:, None] * 9 + (combos.T + 1)
    flat_pairs = [ia * (k + 1) + ib for _, ia, ib, _ in pairs]
    return {"combos": combos, "used": combos >= 0, "lab": np.maximum(combos, 0), "left": combos >= 4,
            "pairs": pairs, "cols": cols.reshape(-1), "flat_pairs": flat_pairs}


def label_upper_joint(fc: np.ndarray, model: dict[str, Any], w_mid: float, gate_m: float,
                      lateral_scale_m: float = 0.06, none_cost: float = 1.5, lateral_cap: float = 1.0,
                      h_far: np.ndarray | None = None) -> np.ndarray:
    """Joint labelling of the upper-body candidates of both sides (fc (k, 3) = forward, w, h).

    Labels 0-3 = R_SHO, R_HIP, R_FEM, R_KNE and 4-7 = L_SHO ... L_KNE. Each candidate may take a
    label whose model height is within ``gate_m``, or none; every injective combination is scored
    by the height error, a soft lateral side term (a marker seen through a gap takes the depth of
    the occluding limb, so the side is not decided by depth alone), and the sagittal segment
    lengths D0 (shoulder-hip), D1 (hip-femur), D2 (femur-knee) between labels of one side
    (fitting pairs earn up to -1). ``h_far`` (k,): see :func:`label_upper_joint_batch`. Returns the
    label per candidate (-1 = none).
    """
    k = len(fc)
    if k == 0:
        return np.zeros(0, np.int64)
    return label_upper_joint_batch(np.asarray(fc)[None], model, w_mid, gate_m, lateral_scale_m, none_cost,
                                   lateral_cap, None if h_far is None else np.asarray(h_far)[None])[0]


def label_upper_joint_batch(fc: np.ndarray, model: dict[str, Any], w_mid: float | np.ndarray, gate_m: float,
                            lateral_scale_m: float = 0.06, none_cost: float = 1.5, lateral_cap: float = 1.0,
                            h_far: np.ndarray | None = None) -> np.ndarray:
    """:func:`label_upper_joint` for F frames with k >= 1 upper-body candidates each (fc (F, k, 3)).

    Frames whose candidates have the same gated label options share one table of combinations
    and are scored together, each exactly as :func:`label_upper_joint` scores it alone (the same
    operations per element); batching only removes the per-frame numpy overhead. ``h_far`` (F, k)
    (version 1.17, :func:`far_plane_heights`): each candidate's height on its ray at the far
    shoulder's lateral plane; the far-side shoulder label (L_SHO) then pays the height error of the
    nearest point of the ray between the restored point and that plane (the near rule restores a far
    shoulder seen past the trunk on the trunk in front of it, up to 0.3 m too near, and along the ray
    several centimetres low), the lateral term still the restored point's. None = version 1.16 (the
    restored height). ``w_mid``: the midplane, m, one for all frames or (F,) one per frame
    (``midline_drift``). Returns the labels (F, k) (-1 = none).
    """
    n_f, k = fc.shape[:2]
    out = np.empty((n_f, k), np.int64)
    w_mids = np.broadcast_to(np.asarray(w_mid, np.float64), (n_f,))[:, None]  # one per frame (midline_drift)
    hexp = np.array([model["heights_m"][j] for j in UPPER] * 2)
    h_err = np.abs(fc[..., 2][..., None] - hexp)  # (F, k, 8) height error per label
    if h_far is not None:
        lo = np.minimum(fc[..., 2], h_far)[..., None]
        hi = np.maximum(fc[..., 2], h_far)[..., None]
        band = np.maximum(np.maximum(lo - hexp[FAR_SHOULDER], hexp[FAR_SHOULDER] - hi), 0.0)
        h_err[..., FAR_SHOULDER] = np.where(np.isfinite(band), band, h_err[..., FAR_SHOULDER])
    near = h_err <= gate_m  # (F, k, 8) labels within the gate
    groups: dict[bytes, list[int]] = {}  # frames by their (k, 8) option mask
    for i in range(n_f):
        groups.setdefault(near[i].tobytes(), []).append(i)
    # the pair terms' "both labelled": a padded candidate k stands for "unused"
    both_pad = np.zeros((k + 1, k + 1), bool)
    both_pad[:k, :k] = True
    for members in groups.values():
        idx = np.array(members)
        n_g = len(idx)
        options = tuple((-1, *np.flatnonzero(row).tolist()) for row in near[members[0]])
        tab = _injective_combos(options)
        w = fc[idx, :, 1]
        # each term per candidate and label (F, k, 9; label -1 = none first), then gathered per
        # combination: the same operations per element as on the (F, M) arrays, on 9 values a candidate
        h_tab = np.empty((n_g, k, 9))
        h_tab[..., 0] = none_cost
        h_tab[..., 1:] = h_err[idx] / 0.05
        lat_l = np.minimum(np.maximum(w_mids[idx] - w, 0) / lateral_scale_m, lateral_cap)
        lat_r = np.minimum(np.maximum(w - w_mids[idx], 0) / lateral_scale_m, lateral_cap)
        lat_tab = np.empty((n_g, k, 9))
        lat_tab[..., 0] = lat_r * 0.0  # no label: False * the right side's term
        lat_tab[..., 1:5] = lat_r[..., None]
        lat_tab[..., 5:] = lat_l[..., None]
        m_n = len(tab["combos"])
        hg = np.take(h_tab.reshape(n_g, -1), tab["cols"], axis=1).reshape(n_g, k, m_n)
        cost = sum_columns([hg[:, i] for i in range(k)])
        # capped: a marker seen through a gap between the legs carries the nearer leg's depth
        lg = np.take(lat_tab.reshape(n_g, -1), tab["cols"], axis=1).reshape(n_g, k, m_n)
        cost += sum_columns([lg[:, i] for i in range(k)])
        sag = fc[idx][..., [0, 2]]
        d = np.zeros((n_g, k + 1, k + 1))
        d[:, :k, :k] = np.linalg.norm(sag[:, :, None, :] - sag[:, None, :, :], axis=-1)
        terms: dict[str, np.ndarray] = {}  # per segment: the same table for both sides
        for (key, _, _, _), flat in zip(tab["pairs"], tab["flat_pairs"], strict=True):
            if key not in terms:
                dm = model[key]
                terms[key] = pair_misfit(d, dm, both_pad).reshape(n_g, -1)
            cost += np.take(terms[key], flat, axis=1)
        out[idx] = tab["combos"][np.argmin(cost, axis=1)]
    return out


def far_plane_heights(fwd: np.ndarray, camera_fc: np.ndarray, w_plane: float | np.ndarray) -> np.ndarray:
    """Height (m) of each candidate (``fwd`` (..., 3) floor coordinates) on its ray at the lateral plane
    ``w_plane`` (m) where that plane lies beyond the restored point (away from the camera), else the
    restored height (version 1.17).

    A far-side shoulder marker is seen past the trunk that stands between it and the camera, so the
    near rule's depth is that of the trunk's surface in front of it (80 simulated trials: 0.20-0.30 m
    too near, median 0.25 m), the marker on the near side of the midline and, along the ray from a
    camera below the shoulder, 3-5 cm low. The marker lies somewhere on the ray behind the restored
    point, no farther than the far shoulder's plane (0.20-0.28 m beyond the midline estimate ``w_mid``
    in those trials). ``camera_fc``: the camera centre in the same coordinates."""
    rel = fwd - camera_fc
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (w_plane - camera_fc[1]) / rel[..., 1]
    beyond = np.isfinite(lam) & (lam > 1.0)
    return np.where(beyond, camera_fc[2] + lam * rel[..., 2], fwd[..., 2])


def validate_distances(lab: np.ndarray, conf: np.ndarray, pos: np.ndarray, model: dict[str, Any],
                        tol: float) -> None:
    """D0-D2 validation of the upper-body labels of all frames (in place): both labels of a pair
    whose 3-D distance is off the model by more than ``tol`` (relative) get half confidence."""
    rows = np.arange(lab.shape[0])
    for base in (0, 7):
        for (a, b), key in (((0, 1), "D0"), ((1, 2), "D1"), ((2, 3), "D2")):
            ia, ib = lab[:, base + a], lab[:, base + b]
            both = (ia >= 0) & (ib >= 0)
            d = np.linalg.norm(pos[rows, np.maximum(ia, 0)] - pos[rows, np.maximum(ib, 0)], axis=-1)
            bad = both & (np.abs(d - model[key]) > tol * model[key])
            conf[bad, base + a] *= 0.5
            conf[bad, base + b] *= 0.5
