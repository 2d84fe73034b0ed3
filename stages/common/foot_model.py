"""Foot triangle model of the subject-model labeller: ankle, heel and toe labels of both feet (step 4).

Paper, Section II-C: the (up to) 6 lowest candidates are the feet; every grouping into a right and
a left foot triangle and every label order is tested against the foot triangle model (pairwise
distances ankle-heel, ankle-toe, heel-toe, heel behind toe, the shank to the knee, model heights),
the left foot placed by its lateral position beyond the right knee.

* :func:`label_feet` / :func:`label_feet_batch`: the foot labels of one frame / of many frames with
  the same number of foot candidates at once;
* :func:`label_all_feet`: the foot labelling of a whole trial, on the restored coordinates and then
  again on the foot labels' lateral planes (:func:`foot_label_planes`, :func:`label_plane_coords`;
  versions 1.10-1.11), the second time with the near foot's boundary from those planes
  (:func:`near_foot_boundary_offset`, version 1.34);
* :func:`border_foot_zones`: the candidates within a foot length of the image's side edges
  (version 1.31);
* :func:`fill_unlabelled_feet`: foot candidates the tracklet vote left unlabelled take their frame's
  free foot labels (step 4b, version 1.2).

Units and frames: metres; floor coordinates (forward, w, h) as in
:mod:`kinegait.stages.common.subject_estimate`. Foot label indices 0-5 = R_ANK, R_HEE, R_TOE, L_ANK,
L_HEE, L_TOE; :data:`FOOT_COLUMNS` are their marker columns (the plugin's label order,
``kinegait.stages.identify.subject_model.LABELS``). ``cfg`` is the plugin's Config
(``SubjectModel.Config``). Version numbers are the subject-model plugin's.
"""

from __future__ import annotations

import itertools
from functools import lru_cache
from typing import Any

import numpy as np
from kinegait.stages.common.label_costs import pair_misfit, sum_columns
from kinegait.stages.common.side_planes import theil_sen_slope
from kinegait.stages.common.subject_estimate import heel_knee_distance

__all__ = [
    "FOOT_COLUMNS",
    "border_foot_zones",
    "fill_unlabelled_feet",
    "foot_label_planes",
    "label_all_feet",
    "label_feet",
    "label_feet_batch",
    "label_plane_coords",
    "lowest_feet",
    "near_foot_boundary_offset",
]

FOOT_COLUMNS = [4, 5, 6, 11, 12, 13]  # R_ANK, R_HEE, R_TOE, L_ANK, L_HEE, L_TOE
_LATERAL = np.array([1.0, 0.0, 1.0, 1.0, 0.0, 1.0])  # foot labels on the foot's lateral side: ankle, toe


@lru_cache(maxsize=8)
def _foot_maps(k: int) -> dict[str, np.ndarray]:
    """All injective maps of k candidates into the 6 foot labels (0-2 right A/H/T, 3-5 left), with
    the per-map index tables the cost needs (label -> candidate, -1 = unused)."""
    maps = np.array(list(itertools.permutations(range(6), k)), np.int64).reshape(-1, k)
    inv = np.full((len(maps), 6), -1)
    np.put_along_axis(inv, maps, np.arange(k)[None, :].repeat(len(maps), 0), axis=1)
    inv_p = np.where(inv >= 0, inv, k)  # a padded candidate k stands for "unused"
    return {"maps": maps, "inv": inv, "side": maps >= 3, "lateral": np.isin(maps, (0, 2, 3, 5)),
            "far_lateral": ((maps == 3) | (maps == 5)).sum(axis=1),
            # flat (k, M) index of each candidate's label in a (F, k, 6) table, and flat (M,) index of
            # label pair (a, b)'s candidates in a (F, k + 1, k + 1) table
            "cols": (np.arange(k)[:, None] * 6 + maps.T).reshape(-1), "inv_p": inv_p,
            "pair": {(a, b): inv_p[:, a] * (k + 1) + inv_p[:, b] for a in range(6) for b in range(6) if a != b}}


def label_feet(fc: np.ndarray, model: dict[str, Any], w_mid: float, knees: tuple[np.ndarray | None, np.ndarray | None]
               = (None, None), lateral_scale_m: float = 0.04, far_lateral_cost: float = 1.0,
               lateral_cap: float = float("inf"), toe_behind_cost: float = 0.0,
               heel_knee_cost: float = 0.0) -> tuple[np.ndarray, float]:
    """Foot labels of up to 6 candidates (floor coords fc (k, 3) = forward, w, h).

    Tests every grouping and label order against the foot triangle model, in the sagittal
    plane (forward, h), where the foot moves and which does not depend on the restored depth:
    pairwise distances ankle-heel, ankle-toe, heel-toe, knee-ankle (shank) when the knee of that
    side is known (``knees`` = (right, left) sagittal positions or None), heel behind ankle and
    toe, and the model heights. The lateral side enters through the lateral markers (ankle and
    5th metatarsal; the posterior heel marker sits near the midline and its surface depth is
    unreliable): ``w_mid`` is the boundary between the feet (the caller places it beyond the
    right knee: the left foot lies farther from the camera). Returns per candidate an index
    into (R_ANK, R_HEE, R_TOE, L_ANK, L_HEE, L_TOE) and the best cost.

    ``far_lateral_cost`` is a visibility prior: the lateral markers of the far (left) foot face
    away from the camera, so a lone far-foot marker is most likely the posterior heel marker.
    One frame of :func:`label_feet_batch`.
    """
    k = len(fc)
    if k == 0:
        return np.zeros(0, np.int64), 0.0
    nan2 = np.full((1, 2), np.nan)
    kr, kl = (nan2 if kn is None else np.asarray(kn, np.float64).reshape(1, 2) for kn in knees)
    labels, cost = label_feet_batch(np.asarray(fc)[None], model, np.array([w_mid], np.float64), kr, kl,
                                    lateral_scale_m, far_lateral_cost, lateral_cap, toe_behind_cost=toe_behind_cost,
                                    heel_knee_cost=heel_knee_cost)
    return labels[0], float(cost[0])


def label_feet_batch(fc: np.ndarray, model: dict[str, Any], w_mid: np.ndarray, knee_r: np.ndarray,
                     knee_l: np.ndarray, lateral_scale_m: float = 0.04, far_lateral_cost: float = 1.0,
                     lateral_cap: float = float("inf"), prior: np.ndarray | None = None,
                     toe_behind_cost: float = 0.0,
                     fc_labels: np.ndarray | None = None,
                     heel_knee_cost: float = 0.0, shared: dict[str, np.ndarray] | None = None,
                     edge_zones: tuple[np.ndarray, np.ndarray] | None = None, edge_cost: float = 0.0,
                     w_near: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`label_feet` for F frames with k >= 1 foot candidates each, at once.

    ``fc`` (F, k, 3) floor coords, ``w_mid`` (F,) m, ``knee_r`` / ``knee_l`` (F, 2) sagittal knee
    positions (NaN row = knee not known). Every frame is scored exactly as :func:`label_feet`
    scores it alone (the same operations per element, so the same labels bit for bit); batching
    only removes the per-frame numpy overhead. ``prior`` (F, k, 6), if given, is added to the cost
    of giving candidate i foot label l. ``toe_behind_cost`` is charged for a toe label behind its
    foot's ankle label (the 5th metatarsal head lies in front of the malleolus in every phase;
    subject-model 1.3). ``fc_labels`` (F, k, 6, 3): each candidate's floor coordinates on each foot
    label's lateral plane (:func:`label_plane_coords`, version 1.10); the heights and sagittal terms
    of a label hypothesis then use the coordinates on that label's plane, the lateral term still
    ``fc``. ``heel_knee_cost`` (version 1.11): a heel label whose foot has no ankle label costs this
    times its knee-heel misfit ``|d - KH| / (0.1 KH)``
    (:func:`~kinegait.stages.common.subject_estimate.heel_knee_distance`) where the knee
    is known, as the ankle label pays its shank misfit; 0 = version 1.10 (leaving the ankle label
    empty and calling the ankle marker the heel escaped the shank term). ``shared``: a dict the
    caller passes to calls on the same ``fc``, ``w_mid``, ``w_near``, ``lateral_scale_m`` and
    ``lateral_cap`` (the two labellings of :func:`label_all_feet` when their boundaries agree): the
    lateral term, which uses ``fc`` and the boundaries alone, is computed once. ``edge_zones`` ((F, k) bool, (F, k) bool; :func:`border_foot_zones`, version 1.31):
    a heel label on a candidate of the first zone whose foot has no toe label, and a toe label on one
    of the second whose foot has no heel label, cost ``edge_cost``. ``w_near`` (F,) m (subject-model
    1.34, :func:`near_foot_boundary_offset`): the right (near) foot's lateral labels are charged beyond
    this boundary instead of ``w_mid``, which the left foot's keep; ``shared`` then belongs to one
    (``w_mid``, ``w_near``) pair. Returns labels (F, k) and best costs (F,).
    """
    n_f, k = fc.shape[:2]
    tab = _foot_maps(k)
    maps, inv_p, pair = tab["maps"], tab["inv_p"], tab["pair"]
    hexp = np.array([model["heights_m"][j] for j in (4, 5, 6)] * 2)
    w, h = fc[..., 1], fc[..., 2]
    m_n = len(maps)

    # every term is computed per candidate and label (F, k, 6) or per candidate pair (F, k + 1,
    # k + 1; row / column k = unused) and then gathered per map: the same operations per element as
    # on the (F, M) arrays (so the same costs bit for bit), on a few values a frame instead of M
    def per_map(table: np.ndarray) -> list[np.ndarray]:
        g = np.take(table.reshape(n_f, -1), tab["cols"], axis=1).reshape(n_f, k, m_n)
        return [g[:, i] for i in range(k)]

    def per_pair(table: np.ndarray, key: tuple[int, int]) -> np.ndarray:
        return np.take(table.reshape(n_f, -1), pair[key], axis=1)

    # per-candidate terms: height prior (soft: the foot rotates) and lateral side
    if fc_labels is None:
        cost = sum_columns(per_map(np.abs(h[..., None] - hexp) / 0.08))
    else:
        fl = np.asarray(fc_labels, np.float64)
        cost = sum_columns(per_map(np.abs(fl[..., 2] - hexp) / 0.08))
    if shared is None or "lateral" not in shared:
        w_r = w_mid if w_near is None else w_near
        lat_r = np.minimum(np.maximum(w - w_r[:, None], 0) / lateral_scale_m, lateral_cap)
        lat_l = np.minimum(np.maximum(w_mid[:, None] - w, 0) / lateral_scale_m, lateral_cap)
        # the lateral markers (ankle, 5th metatarsal) only; the left labels 3-5 take lat_l
        lat_tab = np.concatenate([lat_r[..., None] * _LATERAL[:3], lat_l[..., None] * _LATERAL[3:]], axis=-1)
        lateral = sum_columns(per_map(lat_tab))
        if shared is not None:
            shared["lateral"] = lateral
    else:
        lateral = shared["lateral"]
    cost += lateral
    cost += far_lateral_cost * tab["far_lateral"]
    if prior is not None:
        cost += prior[:, np.arange(k)[None, :], maps].sum(axis=2)
    if edge_zones is not None and edge_cost > 0:
        inv = tab["inv"]
        for zone, lab_at, missing in ((edge_zones[0], 1, 2), (edge_zones[1], 2, 1)):  # heel at entry, toe at exit
            zp = np.concatenate([np.asarray(zone, np.float64), np.zeros((n_f, 1))], axis=1)  # column k = unused
            for s0 in (0, 3):
                cost += edge_cost * zp[:, inv_p[:, s0 + lab_at]] * (inv[:, s0 + missing] < 0)[None, :]
    # pairwise sagittal triangle terms
    both_pad = np.zeros((k + 1, k + 1), bool)
    both_pad[:k, :k] = True
    if fc_labels is None:
        sag = fc[..., [0, 2]]
        d = np.zeros((n_f, k + 1, k + 1))
        d[:, :k, :k] = np.linalg.norm(sag[:, :, None, :] - sag[:, None, :, :], axis=-1)
        fpad = np.concatenate([fc[..., 0], np.zeros((n_f, 1))], axis=1)
    else:  # (F, k + 1, 6, 2) sagittal position of each candidate on each label's plane
        sag_l = np.concatenate([fl[..., [0, 2]], np.zeros((n_f, 1, 6, 2))], axis=1)
        fpad_l = sag_l[..., 0]
    pair_model = {(0, 1): model["AH"], (0, 2): model["AT"], (1, 2): model["HT"]}
    if fc_labels is None:  # without the label planes both sides share the tables
        pair_tabs = {ab: pair_misfit(d, dm, both_pad) for ab, dm in pair_model.items()}
        behind = both_pad & (fpad[:, :, None] > fpad[:, None, :])
        order_tabs = (5.0 * behind, 3.0 * behind,
                      toe_behind_cost * (both_pad & (fpad[:, :, None] < fpad[:, None, :])) if toe_behind_cost else None)
    for s0, knee in ((0, knee_r), (3, knee_l)):
        for (a, b), dm in pair_model.items():
            if fc_labels is None:
                term = pair_tabs[(a, b)]
            else:  # candidate i on label a's plane to candidate j on label b's
                d = np.linalg.norm(sag_l[:, :, None, s0 + a] - sag_l[:, None, :, s0 + b], axis=-1)
                term = pair_misfit(d, dm, both_pad)
            # a fitting pair earns up to -1, a misfit costs up to +1: triangles are kept together
            cost += per_pair(term, (s0 + a, s0 + b))
        if fc_labels is None:
            ht, ha, ta = order_tabs
        else:
            fa, fh, ft = fpad_l[..., s0], fpad_l[..., s0 + 1], fpad_l[..., s0 + 2]
            ht = 5.0 * (both_pad & (fh[:, :, None] > ft[:, None, :]))
            ha = 3.0 * (both_pad & (fh[:, :, None] > fa[:, None, :]))
            ta = toe_behind_cost * (both_pad & (ft[:, :, None] < fa[:, None, :])) if toe_behind_cost else None
        cost += per_pair(ht, (s0 + 1, s0 + 2))  # heel behind toe
        cost += per_pair(ha, (s0 + 1, s0))  # heel behind ankle
        if ta is not None:  # toe ahead of the ankle
            cost += per_pair(ta, (s0 + 2, s0))
        has = np.isfinite(knee).all(axis=1)
        if has.any() and model.get("KA"):
            n_h = int(has.sum())
            ia, ih = inv_p[:, s0], inv_p[:, s0 + 1]
            ank = sag if fc_labels is None else sag_l[:, :k, s0]  # the ankle's plane
            dk = np.concatenate([np.linalg.norm(ank[has] - knee[has][:, None, :], axis=-1),
                                 np.full((n_h, 1), model["KA"])], axis=1)
            _add_rows(cost, np.take(both_pad[0] * np.abs(dk - model["KA"]) / (0.1 * model["KA"]), ia, axis=1), has)
            if heel_knee_cost:
                # a heel without its ankle is tied to the shank through the knee alone: without
                # this a present ankle called "heel" escaped the shank term the ankle label pays
                kh = heel_knee_distance(model)
                hee = sag if fc_labels is None else sag_l[:, :k, s0 + 1]  # the heel's plane
                dh = np.concatenate([np.linalg.norm(hee[has] - knee[has][:, None, :], axis=-1),
                                     np.full((n_h, 1), kh)], axis=1)
                alone = np.zeros((k + 1, k + 1), bool)  # (ankle, heel) candidates: heel used, ankle not
                alone[k, :k] = True
                term = (heel_knee_cost * alone) * np.abs(dh - kh)[:, None, :] / (0.1 * kh)
                _add_rows(cost, np.take(term.reshape(n_h, -1), ia * (k + 1) + ih, axis=1), has)
    best = np.argmin(cost, axis=1)
    return maps[best], cost[np.arange(n_f), best]


def _add_rows(cost: np.ndarray, term: np.ndarray, rows: np.ndarray) -> None:
    """``cost[rows] += term`` in place (``term`` holds the ``rows`` only); every row: without a fancy index."""
    if len(term) == len(cost):
        cost += term
    else:
        cost[rows] += term


def foot_label_planes(fwd: np.ndarray, lab: np.ndarray, min_frames: int = 10, drift: bool = False) -> np.ndarray:
    """Lateral plane w (m) of each foot label (R_ANK, R_HEE, R_TOE, L_ANK, L_HEE, L_TOE) from the
    lateral floor coordinates of its candidates (``lab`` (T, 14) candidate per label); NaN for a
    label found in fewer than ``min_frames`` frames. Version 1.10: their median over the trial, (6,).

    ``drift`` (version 1.11): per frame, (T, 6), a robust line in time (:func:`theil_sen_slope`, the
    intercept the median residual). A subject whose path crosses the walkway (a real walk drifted 0.12 m
    in 3 s) is far from the trial median near the ends of the walk: moved onto it along the oblique
    rays, a foot's markers changed height and forward position by centimetres and the triangle
    misfitted. A trend over the whole trial, unlike a median over a few frames, is not led by a
    run of wrong first-pass labels (the walk's exit, where version 1.10 was needed)."""
    t_n = lab.shape[0]
    out = np.full((t_n, 6) if drift else 6, np.nan)
    frames = np.arange(t_n, dtype=np.float64)
    for i, col in enumerate(FOOT_COLUMNS):
        has = lab[:, col] >= 0
        w = fwd[np.arange(t_n)[has], lab[has, col], 1]
        keep = np.isfinite(w)
        w, tw = w[keep], frames[has][keep]
        if w.size < min_frames:
            continue
        if drift:
            slope = theil_sen_slope(tw, w)
            out[:, i] = float(np.median(w - slope * tw)) + slope * frames
        else:
            out[i] = float(np.median(w))
    return out


def near_foot_boundary_offset(planes: np.ndarray, fwd: np.ndarray, lab: np.ndarray, lo_m: float, hi_m: float,
                              min_frames: int = 10) -> float | None:
    """Offset (m) from the near (right) knee of the boundary between the feet's lateral markers
    (subject-model 1.34): the trial's median, over the frames with a right knee label, of the
    midpoint between the near foot's lateral planes (mean of R_ANK and R_TOE) and the far foot's
    (L_ANK and L_TOE) minus that knee's lateral coordinate, clipped to [``lo_m``, max(``lo_m``,
    ``hi_m``)] (the near foot's boundary never inside the far foot's, ``lo_m``); None with fewer than
    ``min_frames`` such frames.

    ``planes``: :func:`foot_label_planes` of a first labelling ((6,) or (T, 6), NaN = not found);
    ``fwd`` (T, B, 3) floor coordinates (forward, w, h) and ``lab`` (T, 14) its candidate per label.
    The planes are medians (or trends) of the restored lateral positions, so the midpoint includes
    the far foot's restored-depth bias towards the near foot, as the labelling's lateral term sees
    it. Truth of the generated trials: near ankle and toe 0.03-0.04 m, far 0.11-0.15 m beyond the near
    knee; renders of real walks: near ankle up to 0.07 m (the s09 render's entering foot 0.10-0.11 m),
    where the fixed boundary (knee + 0.05 m) put a near foot on the far side."""
    t_n = lab.shape[0]
    pl = np.broadcast_to(np.asarray(planes, np.float64), (t_n, 6))
    near, far = pl[:, [0, 2]], pl[:, [3, 5]]
    t = np.flatnonzero(np.isfinite(near).any(axis=1) & np.isfinite(far).any(axis=1) & (lab[:, 3] >= 0))
    if t.size < min_frames:
        return None
    mid = 0.5 * (np.nanmean(near[t], axis=1) + np.nanmean(far[t], axis=1))  # each row has a plane per side
    d = mid - fwd[t, lab[t, 3], 1]
    d = d[np.isfinite(d)]
    return float(np.clip(np.median(d), lo_m, max(lo_m, hi_m))) if d.size >= min_frames else None


def label_plane_coords(fwd: np.ndarray, planes: np.ndarray, camera_fc: np.ndarray) -> np.ndarray:
    """Floor coordinates (T, B, 6, 3) of every candidate moved along its ray onto each foot label's
    lateral plane ``planes`` (6,) (version 1.10) or (T, 6) per frame (version 1.11); a NaN plane keeps
    the restored coordinates.

    A foot marker's restored depth errs by up to a leg separation (a far-foot marker takes the near
    foot's surface), and away from the image centre the ray is oblique, so the error moves the
    forward coordinate too (about 0.75 x the depth error at the image edge): the foot triangle
    then misfits, while the pixel is right. On the plane of the label a hypothesis gives it, the
    marker's forward position and height are right up to that marker's lateral sway.
    ``camera_fc``: the camera centre in the same coordinates (the rays pass through it; floor
    coordinates are affine in camera space).
    """
    rel = fwd - camera_fc
    planes = np.asarray(planes, np.float64)
    if planes.ndim == 2:  # per-frame planes (T, 6), version 1.11
        planes = planes[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (planes - camera_fc[1]) / rel[..., 1, None]  # (T, B, 6)
    # a ray parallel to the plane, behind the camera, or a label without a plane: restored coordinates
    lam = np.where(np.isfinite(lam) & (lam > 0), lam, 1.0)
    return camera_fc + lam[..., None] * rel[..., None, :]


def border_foot_zones(cen_x_px: np.ndarray, z_m: np.ndarray, heel_toe_m: float, fx_px: float, width_px: int,
                      toward_plus_x: bool) -> tuple[np.ndarray, np.ndarray]:
    """Candidates (T, B) within one foot length of the image's side edges (version 1.31): (near the
    edge the subject comes from, near the edge it walks to).

    A foot crossing the image edge is cut: entering, its front is in view first; leaving, its back
    stays in view last. A candidate less than one foot length (``heel_toe_m`` at its depth ``z_m``,
    camera Z, through ``fx_px``) from the edge the subject comes from (the left one when walking
    towards +x, ``toward_plus_x``) has the space behind it outside the image: as a toe its heel and
    ankle are out of view, as a heel its toe would lie in view. :func:`label_feet_batch` charges a heel
    label there whose foot has no toe label (and a toe label near the other edge whose foot has no
    heel label): a lone far toe at the entry was labelled heel by the far foot's visibility prior for
    12 frames, and the tracklet vote then kept that label over the toe's whole stance.
    ``cen_x_px``: centroid columns (T, B), px."""
    with np.errstate(invalid="ignore", divide="ignore"):
        foot_px = heel_toe_m * fx_px / np.asarray(z_m, np.float64)
    x = np.asarray(cen_x_px, np.float64)
    to_entry = x if toward_plus_x else (width_px - 1) - x
    to_exit = (width_px - 1) - x if toward_plus_x else x
    return np.nan_to_num(to_entry < foot_px).astype(bool), np.nan_to_num(to_exit < foot_px).astype(bool)


def _foot_candidates(ok: np.ndarray, fwd: np.ndarray, model: dict[str, Any], t: int) -> np.ndarray | None:
    """Foot candidates of frame t: the (up to) 6 lowest below the model's foot height."""
    sel = np.flatnonzero(ok[t])
    return lowest_feet(sel, fwd[t, sel, 2], model["foot_max_m"])


def lowest_feet(sel: np.ndarray, h: np.ndarray, foot_max_m: float) -> np.ndarray | None:
    """Of candidates ``sel`` at heights ``h`` (m), the (up to) 6 lowest below ``foot_max_m``, else None."""
    low = h < foot_max_m
    return sel[low][np.argsort(h[low])][:6] if low.any() else None


def _foot_jobs(fwd: np.ndarray, lab: np.ndarray, model: dict[str, Any], w_mid: float | np.ndarray, cfg,
               feet_of: list[np.ndarray | None], near_offset_m: float | None = None
               ) -> dict[int, list[tuple[int, np.ndarray, float, np.ndarray, np.ndarray, float]]]:
    """Foot-labelling jobs per candidate count: (frame, candidates, left-foot boundary w, right and
    left sagittal knee positions, right-foot boundary w) from the frame's knee labels in ``lab``;
    ``w_mid`` (m) one for all frames or (T,) one per frame. The right foot's boundary is the knee +
    ``near_offset_m`` (:func:`near_foot_boundary_offset`) where that is given and the knee's lateral
    position is known (the frame's knee label, else the trial's ``knee_w_m``), else the left foot's."""
    nan2 = np.full(2, np.nan)
    jobs: dict[int, list[tuple[int, np.ndarray, float, np.ndarray, np.ndarray, float]]] = {}
    for t, feet in enumerate(feet_of):
        if feet is None:
            continue
        # left foot placement: beyond the right knee (this frame's, else the trial's)
        knee_w = float(fwd[t, lab[t, 3], 1]) if lab[t, 3] >= 0 else model.get("knee_w_m")
        w_t = float(np.asarray(w_mid)[t] if np.ndim(w_mid) else w_mid)  # the frame's midplane (midline_drift: per frame)
        w_feet = w_near = w_t
        if knee_w is not None and np.isfinite(knee_w):
            w_feet = knee_w + cfg.foot_midline_offset_m
            w_near = w_feet if near_offset_m is None else knee_w + near_offset_m
        # sagittal knee positions (forward, h) of both sides; NaN = not labelled in this frame
        # (labelled candidates have finite floor coordinates, so NaN means "unknown" only)
        kr, kl = (fwd[t, lab[t, j]][[0, 2]] if lab[t, j] >= 0 else nan2 for j in (3, 10))
        jobs.setdefault(len(feet), []).append((t, feet, w_feet, kr, kl, w_near))
    return jobs


def _foot_batches(jobs, fwd) -> list[dict[str, Any]]:
    """:func:`_foot_jobs` as :func:`label_feet_batch`'s arrays per candidate count (frames ``ts`` (F, 1),
    candidates ``feet`` (F, k), their floor coordinates, ``w_mid``, knees, ``w_near`` and a ``shared`` cache),
    shared by both labellings of :func:`label_all_feet` unless the second one's near-foot boundary
    differs (version 1.34: built again, with a fresh cache)."""
    out = []
    for batch in jobs.values():
        ts = np.array([job[0] for job in batch])[:, None]
        feet = np.stack([job[1] for job in batch])
        out.append({"ts": ts, "feet": feet, "fc": fwd[ts, feet], "w_mid": np.array([job[2] for job in batch], np.float64),
                    "knee_r": np.stack([job[3] for job in batch]), "knee_l": np.stack([job[4] for job in batch]),
                    "w_near": np.array([job[5] for job in batch], np.float64), "shared": {}})
    return out


def _label_feet_jobs(jobs, fwd, model, cfg, lab, conf, score, fwd_lab, edge_zones=None) -> None:
    """Foot labels of :func:`_foot_batches` (in place), on the label planes' coordinates ``fwd_lab``
    (T, B, 6, 3) if given, with the image-edge zones ``edge_zones`` ((T, B) bool x 2) if given."""
    for job in jobs:
        ts, feet = job["ts"], job["feet"]
        labels, _ = label_feet_batch(job["fc"], model, job["w_mid"], job["knee_r"], job["knee_l"],
                                     far_lateral_cost=cfg.far_lateral_cost, toe_behind_cost=cfg.toe_behind_cost,
                                     edge_zones=None if edge_zones is None else (edge_zones[0][ts, feet],
                                                                                 edge_zones[1][ts, feet]),
                                     edge_cost=cfg.border_foot_cost,
                                     fc_labels=None if fwd_lab is None else fwd_lab[ts, feet],
                                     heel_knee_cost=cfg.heel_knee_cost, shared=job["shared"], w_near=job["w_near"])
        col = np.where(labels < 3, 4 + labels, 11 + (labels - 3))  # foot label -> marker column
        lab[ts, col] = feet
        conf[ts, col] = score[ts, feet]


def fill_unlabelled_feet(lab: np.ndarray, conf: np.ndarray, ok: np.ndarray, fwd: np.ndarray,
                         model: dict[str, Any], w_mid: float | np.ndarray, cfg, score: np.ndarray,
                         fwd_lab: np.ndarray | None = None, candidates: list[np.ndarray | None] | None = None,
                         edge_zones: tuple[np.ndarray, np.ndarray] | None = None,
                         near_offset_m: float | None = None, label_prior: np.ndarray | None = None) -> None:
    """Version 1.2: foot candidates the tracklet vote left without a label (in place).

    The vote drops a one-frame tracklet's label where a longer tracklet claims it (the first
    frames of a trial, a foot marker reappearing), and the candidate stays unlabelled although a
    foot label of that frame is free. The foot model labels the frame's foot candidates again
    with the voted labels fixed (a prior of -100 on each voted label, +100 on giving another
    candidate a taken label) and the unlabelled candidates take their free labels. ``candidates``: the
    frames' :func:`_foot_candidates` when the caller has them
    (:func:`~kinegait.stages.identify.subject_model.label_frames`' ``feet_out``). ``edge_zones``: as
    :func:`label_all_feet` (version 1.33; the labelling charges the image-edge terms of
    ``cfg.border_foot_cost`` here too). ``near_offset_m``: the right foot's boundary offset from the
    knee (:func:`near_foot_boundary_offset`, version 1.34; None = the left foot's boundary).
    ``label_prior`` (T, 6): per-frame costs of the foot labels (:func:`absent_far_heel_prior`, version 1.37)."""
    t_n = lab.shape[0]
    col_of = np.array(FOOT_COLUMNS)
    feet_of: list[np.ndarray | None] = [None] * t_n
    for t in range(t_n):
        feet = _foot_candidates(ok, fwd, model, t) if candidates is None else candidates[t]
        if feet is None:
            continue
        held = lab[t, col_of]
        # (sets: np.isin costs ~50 us on arrays this small)
        have = set(feet.tolist())
        if have <= set(held.tolist()) or (held >= 0).all() or have <= set(lab[t].tolist()):
            continue
        feet_of[t] = feet
    for batch in _foot_jobs(fwd, lab, model, w_mid, cfg, feet_of, near_offset_m).values():
        ts = np.array([job[0] for job in batch])
        feet = np.stack([job[1] for job in batch])
        held = lab[ts][:, col_of]  # (F, 6) candidate per foot label
        mine = feet[:, :, None] == held[:, None, :]  # (F, k, 6)
        taken = (held >= 0)[:, None, :] & ~mine
        elsewhere = np.isin(feet, lab[ts][:, [j for j in range(14) if j not in col_of]].reshape(len(ts), -1))
        prior = np.where(mine, -100.0, np.where(taken, 100.0, 0.0))
        if label_prior is not None:
            prior = prior + label_prior[ts][:, None, :]
        labels, _ = label_feet_batch(fwd[ts[:, None], feet], model, np.array([job[2] for job in batch], np.float64),
                                     np.stack([job[3] for job in batch]), np.stack([job[4] for job in batch]),
                                     far_lateral_cost=cfg.far_lateral_cost, prior=prior,
                                     toe_behind_cost=cfg.toe_behind_cost,
                                     fc_labels=None if fwd_lab is None else fwd_lab[ts[:, None], feet],
                                     heel_knee_cost=cfg.heel_knee_cost,
                                     edge_zones=None if edge_zones is None else (edge_zones[0][ts[:, None], feet],
                                                                                 edge_zones[1][ts[:, None], feet]),
                                     edge_cost=cfg.border_foot_cost,
                                     w_near=np.array([job[5] for job in batch], np.float64))
        for f, t in enumerate(ts):
            for i, b in enumerate(feet[f]):
                col = int(col_of[labels[f, i]])
                if not mine[f, i].any() and not elsewhere[f, i] and lab[t, col] < 0:
                    lab[t, col] = b
                    conf[t, col] = 0.5 * score[t, b]


def absent_far_heel_prior(lab: np.ndarray, far_lateral_cost: float, min_frames: int) -> np.ndarray | None:
    """Per-frame foot-label costs (T, 6) that turn the far foot's visibility prior round where its heel
    marker is missing (subject-model 1.37), or None where no frame is such.

    The prior (``far_lateral_cost``: a lone far-foot marker is the heel, whose lateral ankle and toe
    markers face away from the camera) is wrong when the heel marker itself is gone: fallen off, or
    not in the capture (the s09 render's left heel marker is missing from 3.2 s on, and at the exit the
    far ankle and toe, each seen alone, were called the heel). The frames where ``lab`` holds the far
    foot's whole triangle (L_ANK, L_HEE and L_TOE: the heel is there) cut the trial into runs (the run
    before the first such frame and the one after the last included; a trial without one is one run).
    A run's frames are such when it holds at least ``min_frames`` frames of the far foot seen whole
    without its heel (L_ANK and L_TOE, no L_HEE); a heel labelled with only one other far-foot marker
    is no evidence either way (the ankle or toe called heel is what the prior itself gives). There the
    lateral labels' prior is taken back and the heel label pays it instead. On 150 simulated trials
    (the image-quality sweep and the held-out cohort) runs were so flagged in 8; only s09's (its heel
    marker gone) held heel labels."""
    t_n = len(lab)
    if t_n == 0 or min_frames <= 0:
        return None
    ank, hee, toe = (lab[:, c] >= 0 for c in (11, 12, 13))
    run = np.cumsum(ank & hee & toe)  # run id: the number of whole triangles so far
    whole = ank & toe & ~hee
    evidence = np.bincount(run, weights=whole, minlength=run[-1] + 1)
    absent = (evidence[run] >= min_frames) & ~(ank & hee & toe)
    if not absent.any():
        return None
    prior = np.zeros((t_n, 6))
    prior[absent, 3] = prior[absent, 5] = -far_lateral_cost
    prior[absent, 4] = far_lateral_cost
    return prior


def label_all_feet(fwd: np.ndarray, lab: np.ndarray, conf: np.ndarray, score: np.ndarray, model: dict[str, Any],
                   w_mid: float | np.ndarray, cfg, feet_of: list[np.ndarray | None], camera_fc: np.ndarray | None = None,
                   edge_zones: tuple[np.ndarray, np.ndarray] | None = None,
                   near_out: list[float] | None = None) -> np.ndarray | None:
    """Foot labels of every frame (step 4; writes the foot columns of ``lab`` / ``conf``), after the
    upper body's (the left-foot boundary and the shank terms use the frame's knee labels).

    ``feet_of``: each frame's foot candidates (:func:`lowest_feet`, None where there are none); the
    frames with the same number of them are labelled together (:func:`label_feet_batch`). With
    ``camera_fc`` (the camera centre in ``fwd``'s coordinates; version 1.10) the feet are labelled
    again on the foot labels' planes (:func:`foot_label_planes` of the first labelling, following the
    path's drift with ``cfg.foot_plane_drift``, version 1.11; :func:`label_plane_coords`), whose
    coordinates (T, B, 6, 3) are returned (None without ``camera_fc``). ``edge_zones``: see
    :func:`label_feet_batch` (version 1.31). With ``cfg.foot_plane_boundary`` (version 1.34) the second
    labelling charges the right foot's lateral labels beyond the knee + :func:`near_foot_boundary_offset`
    of the first labelling's planes, which ``near_out``, a list, receives (where there is one)."""
    jobs = _foot_batches(_foot_jobs(fwd, lab, model, w_mid, cfg, feet_of), fwd)
    _label_feet_jobs(jobs, fwd, model, cfg, lab, conf, score, None, edge_zones)
    if camera_fc is None:
        return None
    planes = foot_label_planes(fwd, lab, drift=cfg.foot_plane_drift)
    if cfg.foot_plane_boundary:
        near = near_foot_boundary_offset(planes, fwd, lab, cfg.foot_midline_offset_m, cfg.foot_plane_boundary_max_m)
        if near is not None:  # the knee labels are the first labelling's: the same jobs, new boundaries
            jobs = _foot_batches(_foot_jobs(fwd, lab, model, w_mid, cfg, feet_of, near), fwd)
            if near_out is not None:
                near_out.append(near)
    fwd_lab = label_plane_coords(fwd, planes, camera_fc)
    lab[:, FOOT_COLUMNS] = -1
    conf[:, FOOT_COLUMNS] = 0.0
    _label_feet_jobs(jobs, fwd, model, cfg, lab, conf, score, fwd_lab, edge_zones)
    return fwd_lab
