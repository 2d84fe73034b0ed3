"""subject-model speed-ups keep the labels: the rewritten sums and minima give the same floats
as the expressions they replace (the reference forms are written out here)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from kinegait.stages.common.depth_restore import (
    histogram_depths,
    sorted_valid,
    sorted_windows,
    square_windows,
    take_pixels,
    window_order,
)
from kinegait.stages.common.foot_model import _foot_maps, label_feet_batch
from kinegait.stages.common.label_costs import sum_columns
from kinegait.stages.common.subject_estimate import STATURE_FRACTIONS, UPPER, fit_stature, heel_knee_distance
from kinegait.stages.common.tracklets import extend_labels, link_tracklets
from kinegait.stages.common.upper_body_model import _injective_combos, label_upper_joint_batch


@pytest.mark.parametrize("k", range(1, 10))
def test_sum_columns_equals_numpy_sum(k) -> None:
    """Bit for bit the reduction over a last axis of length k (numpy sums < 8 elements in order)."""
    rng = np.random.default_rng(k)
    x = rng.random((30, 200, k)) * 10.0 ** rng.uniform(-4, 4, (30, 200, k))
    assert np.array_equal(sum_columns([x[..., i] for i in range(k)]), x.sum(axis=2))


def _ref_fit_stature(h, lo_m=1.3, hi_m=2.1, cap_m=0.08, thigh_band_cost_m=0.02, knee_support_frac=0.1,
                     knee_tol_m=0.06):
    h = np.asarray(h, np.float64)
    h = h[np.isfinite(h)]
    if h.size == 0:
        return 1.7
    grid = np.arange(lo_m, hi_m + 1e-9, 0.005)
    sample = h if h.size <= 4000 else np.random.default_rng(0).choice(h, 4000, replace=False)
    anchors = UPPER if thigh_band_cost_m is None else (0, 1, 3)
    exp = grid[:, None] * np.array([STATURE_FRACTIONS[j] for j in anchors])[None, :]
    d = np.abs(sample[None, :, None] - exp[:, None, :]).min(axis=2)
    if thigh_band_cost_m is not None:
        knee, hip = grid[:, None] * STATURE_FRACTIONS[3], grid[:, None] * STATURE_FRACTIONS[1]
        in_band = (sample[None, :] > knee) & (sample[None, :] < hip)
        d = np.where(in_band, np.minimum(d, thigh_band_cost_m), d)
    cost = np.minimum(d, cap_m).sum(axis=1)
    if knee_support_frac > 0:
        near_knee = np.abs(sample[None, :] - grid[:, None] * STATURE_FRACTIONS[3]) <= knee_tol_m
        missing = np.clip(knee_support_frac - near_knee.mean(axis=1), 0.0, None)
        cost = cost + missing * sample.size * cap_m / knee_support_frac
    return float(grid[int(np.argmin(cost))])


@pytest.mark.parametrize("band", [0.02, None])
def test_fit_stature_equals_reference(band) -> None:
    rng = np.random.default_rng(5)
    for stature in (1.45, 1.72, 1.95):
        h = np.concatenate([rng.normal(f * stature, 0.02, 150) for f in (0.818, 0.52, 0.40, 0.285)]
                           + [rng.uniform(0.3, 1.7, 100), [np.nan]])
        for sub in (h, h[150:], h[::7]):
            assert fit_stature(sub, thigh_band_cost_m=band) == _ref_fit_stature(sub, thigh_band_cost_m=band)


def _ref_height_modes(h, template, bin_m=0.01, sigma_m=0.02, min_mass=0.04):
    import itertools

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
    modes = []
    for i in np.flatnonzero(peak) + 1:
        near = np.abs(h - centres[i]) < 2 * sigma_m
        if near.mean() >= min_mass:
            modes.append((float(np.median(h[near])), float(near.mean())))
    if not modes:
        return {}
    modes = sorted(sorted(modes, key=lambda m: -m[1])[:4], key=lambda m: -m[0])
    best, best_cost = None, np.inf
    for combo in itertools.combinations(range(4), len(modes)):
        cost = sum(abs(m[0] - template[j]) for m, j in zip(modes, combo, strict=True))
        if cost < best_cost:
            best, best_cost = combo, cost
    return {UPPER[j]: m[0] for m, j in zip(modes, best, strict=True)} if best is not None else {}


def test_height_modes_equal_reference() -> None:
    from kinegait.stages.common.subject_estimate import height_modes_to_labels

    rng = np.random.default_rng(6)
    template = [1.43, 0.91, 0.70, 0.50]
    for n in (5, 40, 400):
        h = np.concatenate([rng.normal(m, 0.015, n) for m in template] + [rng.uniform(0.3, 1.6, n // 3)])
        for sub in (h, h[n:], h[::5]):
            assert height_modes_to_labels(sub, template) == _ref_height_modes(sub, template)


# ---- the joint upper-body and foot labelling before the column sums (subject-model 1.7 as first written)
def _ref_label_upper_joint_batch(fc: np.ndarray, model: dict[str, Any], w_mid: float, gate_m: float,
                            lateral_scale_m: float = 0.06, none_cost: float = 1.5, lateral_cap: float = 1.0
                            ) -> np.ndarray:
    """:func:`label_upper_joint` for F frames with k >= 1 upper-body candidates each (fc (F, k, 3)).

    Frames whose candidates have the same gated label options share one table of combinations
    and are scored together, each exactly as :func:`label_upper_joint` scores it alone (the same
    operations per element); batching only removes the per-frame numpy overhead. Returns the
    labels (F, k) (-1 = none).
    """
    n_f, k = fc.shape[:2]
    out = np.empty((n_f, k), np.int64)
    hexp = np.array([model["heights_m"][j] for j in UPPER] * 2)
    near = np.abs(fc[..., 2][..., None] - hexp) <= gate_m  # (F, k, 8) labels within the gate
    groups: dict[tuple[tuple[int, ...], ...], list[int]] = {}
    for i in range(n_f):
        groups.setdefault(tuple((-1, *np.flatnonzero(row).tolist()) for row in near[i]), []).append(i)
    for options, members in groups.items():
        idx = np.array(members)
        tab = _injective_combos(options)
        used = tab["used"]
        h, w = fc[idx, :, 2], fc[idx, :, 1]
        cost = np.where(used[None], np.abs(h[:, None, :] - hexp[tab["lab"]][None]) / 0.05, none_cost).sum(axis=2)
        lat_l = np.minimum(np.maximum(w_mid - w, 0) / lateral_scale_m, lateral_cap)
        lat_r = np.minimum(np.maximum(w - w_mid, 0) / lateral_scale_m, lateral_cap)
        # capped: a marker seen through a gap between the legs carries the nearer leg's depth
        cost += (used[None] * np.where(tab["left"][None], lat_l[:, None, :], lat_r[:, None, :])).sum(axis=2)
        sag = fc[idx][..., [0, 2]]
        d = np.zeros((len(idx), k + 1, k + 1))
        d[:, :k, :k] = np.linalg.norm(sag[:, :, None, :] - sag[:, None, :, :], axis=-1)
        rows = np.arange(len(idx))[:, None]
        for key, ia, ib, both in tab["pairs"]:
            dm = model[key]
            cost += both * (np.minimum(np.abs(d[rows, ia[None], ib[None]] - dm) / (0.25 * dm), 2.0) - 1.0)
        out[idx] = tab["combos"][np.argmin(cost, axis=1)]
    return out


def _ref_label_feet_batch(fc: np.ndarray, model: dict[str, Any], w_mid: np.ndarray, knee_r: np.ndarray,
                     knee_l: np.ndarray, lateral_scale_m: float = 0.04, far_lateral_cost: float = 1.0,
                     lateral_cap: float = float("inf"), prior: np.ndarray | None = None,
                     toe_behind_cost: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """:func:`label_feet` for F frames with k >= 1 foot candidates each, at once.

    ``fc`` (F, k, 3) floor coords, ``w_mid`` (F,) m, ``knee_r`` / ``knee_l`` (F, 2) sagittal knee
    positions (NaN row = knee not known). Every frame is scored exactly as :func:`label_feet`
    scores it alone (the same operations per element, so the same labels bit for bit); batching
    only removes the per-frame numpy overhead. ``prior`` (F, k, 6), if given, is added to the cost
    of giving candidate i foot label l. ``toe_behind_cost`` is charged for a toe label behind its
    foot's ankle label (the 5th metatarsal head lies in front of the malleolus in every phase;
    subject-model 1.3). Returns labels (F, k) and best costs (F,).
    """
    n_f, k = fc.shape[:2]
    tab = _foot_maps(k)
    maps, inv = tab["maps"], tab["inv"]
    hexp = np.array([model["heights_m"][j] for j in (4, 5, 6)] * 2)
    f, w, h = fc[..., 0], fc[..., 1], fc[..., 2]
    # per-candidate terms: height prior (soft: the foot rotates) and lateral side
    cost = (np.abs(h[:, None, :] - hexp[maps][None]) / 0.08).sum(axis=2)
    lat_r = np.minimum(np.maximum(w - w_mid[:, None], 0) / lateral_scale_m, lateral_cap)
    lat_l = np.minimum(np.maximum(w_mid[:, None] - w, 0) / lateral_scale_m, lateral_cap)
    cost += (np.where(tab["side"][None], lat_l[:, None, :], lat_r[:, None, :]) * tab["lateral"][None]).sum(axis=2)
    cost += far_lateral_cost * tab["far_lateral"]
    if prior is not None:
        cost += prior[:, np.arange(k)[None, :], maps].sum(axis=2)
    # pairwise sagittal triangle terms (a padded candidate k stands for "unused")
    sag = fc[..., [0, 2]]
    d = np.zeros((n_f, k + 1, k + 1))
    d[:, :k, :k] = np.linalg.norm(sag[:, :, None, :] - sag[:, None, :, :], axis=-1)
    fpad = np.concatenate([f, np.zeros((n_f, 1))], axis=1)
    inv_p = np.where(inv >= 0, inv, k)
    used = inv >= 0
    rows = np.arange(n_f)[:, None]
    pair_model = {(0, 1): model["AH"], (0, 2): model["AT"], (1, 2): model["HT"]}
    for s0, knee in ((0, knee_r), (3, knee_l)):
        for (a, b), dm in pair_model.items():
            both = used[:, s0 + a] & used[:, s0 + b]
            dd = d[rows, inv_p[None, :, s0 + a], inv_p[None, :, s0 + b]]
            # a fitting pair earns up to -1, a misfit costs up to +1: triangles are kept together
            cost += both * (np.minimum(np.abs(dd - dm) / (0.25 * dm), 2.0) - 1.0)
        ia, ih, it = inv_p[:, s0], inv_p[:, s0 + 1], inv_p[:, s0 + 2]
        cost += 5.0 * (used[:, s0 + 1] & used[:, s0 + 2] & (fpad[:, ih] > fpad[:, it]))  # heel behind toe
        cost += 3.0 * (used[:, s0 + 1] & used[:, s0] & (fpad[:, ih] > fpad[:, ia]))  # heel behind ankle
        if toe_behind_cost:
            cost += toe_behind_cost * (used[:, s0 + 2] & used[:, s0] & (fpad[:, it] < fpad[:, ia]))  # toe ahead
        has = np.isfinite(knee).all(axis=1)
        if has.any() and model.get("KA"):
            dk = np.concatenate([np.linalg.norm(sag[has] - knee[has][:, None, :], axis=-1),
                                 np.full((int(has.sum()), 1), model["KA"])], axis=1)
            cost[has] += used[:, s0] * np.abs(dk[:, ia] - model["KA"]) / (0.1 * model["KA"])
    best = np.argmin(cost, axis=1)
    return maps[best], cost[np.arange(n_f), best]


def _model(rng: np.random.Generator) -> dict:
    return {"heights_m": {0: 1.43, 1: 0.91, 2: 0.70, 3: 0.50, 4: 0.07, 5: 0.05, 6: 0.03},
            "D0": 0.52, "D1": 0.21, "D2": 0.2, "AH": 0.07, "AT": 0.15, "HT": 0.21, "KA": 0.43}


@pytest.mark.parametrize("k", range(1, 9))
def test_label_upper_joint_batch_equals_reference(k) -> None:
    """The column sums and flat takes give the labels the (F, M, k) reductions gave, bit for bit
    (the costs' argmin), for every candidate count the labeller batches (1..8)."""
    rng = np.random.default_rng(10 + k)
    model = _model(rng)
    h = rng.choice([1.43, 0.91, 0.70, 0.50], (40, k)) + rng.normal(0, 0.04, (40, k))
    fc = np.stack([rng.uniform(-1, 1, (40, k)), rng.normal(0.1, 0.1, (40, k)), h], axis=-1)
    assert np.array_equal(label_upper_joint_batch(fc, model, 0.1, 0.12), _ref_label_upper_joint_batch(fc, model, 0.1, 0.12))


@pytest.mark.parametrize("k", range(1, 7))
def test_label_feet_batch_equals_reference(k) -> None:
    rng = np.random.default_rng(20 + k)
    model = _model(rng)
    fc = np.stack([rng.uniform(-0.3, 0.3, (30, k)), rng.normal(0.1, 0.1, (30, k)), rng.uniform(0, 0.12, (30, k))], axis=-1)
    w_mid = rng.normal(0.1, 0.05, 30)
    knee_r = np.where(rng.random((30, 1)) > 0.3, rng.normal([0.0, 0.5], 0.05, (30, 2)), np.nan)
    knee_l = np.where(rng.random((30, 1)) > 0.3, rng.normal([0.0, 0.5], 0.05, (30, 2)), np.nan)
    prior = rng.choice([0.0, -100.0, 100.0], (30, k, 6), p=[0.8, 0.1, 0.1])
    for kw in ({}, {"prior": prior, "toe_behind_cost": 2.0}):
        got = label_feet_batch(fc, model, w_mid, knee_r, knee_l, **kw)
        want = _ref_label_feet_batch(fc, model, w_mid, knee_r, knee_l, **kw)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


# ---- link_tracklets and extend_labels before the speed-ups (tracking as of subject-model 1.7)
def _ref_link_tracklets(cen: np.ndarray, ok: np.ndarray, time_s: np.ndarray, gate_px: float = 8.0,
                   gate_still_px: float = 3.5, ratio: float = 2.0, margin_px: float = 2.0,
                   max_dt_s: float = 0.1, hint_vel: np.ndarray | None = None) -> np.ndarray:
    """Tracklet id per candidate (T, B) (-1 where ``ok`` is False), ids 0..N-1.

    Candidate k of frame t+1 continues the tracklet of candidate i of frame t when each is the
    other's nearest (distance from the tracklet's constant-velocity prediction, velocity from its
    last two samples and the real time steps), the distance is below ``gate_px`` (``gate_still_px``
    for a tracklet of one sample, predicted to move with the subject, the median velocity of the
    tracklets linked in the previous frame, or to stand still, whichever is nearer), and the runner-up of both the row and
    the column is farther than ``ratio`` times the distance plus ``margin_px``. Frames more than
    ``max_dt_s`` apart (dropped frames) are not linked. ``hint_vel`` (T, B, 2) px/s, NaN where
    unknown, is a velocity guess for a candidate that starts a tracklet (e.g. from the per-frame
    labels: the displacement from the candidate of the same label in the previous frame); such a
    tracklet is linked like one with a known velocity.
    """
    cen = np.asarray(cen, np.float64)
    ok = np.asarray(ok, bool)
    t_n, b_n = ok.shape
    tid = np.full((t_n, b_n), -1, np.int64)
    if t_n == 0:
        return tid
    nxt = 0
    prev_idx = np.flatnonzero(ok[0])
    tid[0, prev_idx] = np.arange(len(prev_idx))
    nxt = len(prev_idx)
    vel = np.zeros((b_n, 2))  # per slot of the previous frame: velocity of its tracklet, px/s
    has_v = np.zeros(b_n, bool)
    body_v = np.zeros(2)  # the subject's image velocity: median of the linked tracklets', px/s
    for t in range(1, t_n):
        cur_idx = np.flatnonzero(ok[t])
        new_vel = np.zeros((b_n, 2))
        new_has = np.zeros(b_n, bool)
        if hint_vel is not None:  # tracklets of one sample with a velocity guess
            hint = np.isfinite(hint_vel[t - 1, :, 0]) & ~has_v
            vel = np.where(hint[:, None], hint_vel[t - 1], vel)
            has_v = has_v | hint
        dt = float(time_s[t] - time_s[t - 1])
        linked = np.zeros(len(cur_idx), bool)
        if len(prev_idx) and len(cur_idx) and 0 < dt <= max_dt_s:
            p = cen[t - 1, prev_idx]
            c = cen[t, cur_idx]
            q = p + np.where(has_v[prev_idx, None], vel[prev_idx], body_v[None, :]) * dt
            d = np.hypot(q[:, None, 0] - c[None, :, 0], q[:, None, 1] - c[None, :, 1])
            # a tracklet of one sample moves with the subject or stands still (a stance foot)
            d_still = np.hypot(p[:, None, 0] - c[None, :, 0], p[:, None, 1] - c[None, :, 1])
            d = np.where(has_v[prev_idx, None], d, np.minimum(d, d_still))
            gate = np.where(has_v[prev_idx], gate_px, gate_still_px)
            n_p, n_c = d.shape
            rows = np.arange(n_p)
            k = d.argmin(axis=1)
            mutual = d.argmin(axis=0)[k] == rows
            dik = d[rows, k]
            # runners-up: the second smallest of the row and of the column (the best is the pair)
            r2 = np.partition(d, 1, axis=1)[:, 1] if n_c > 1 else np.full(n_p, np.inf)
            c2 = np.partition(d, 1, axis=0)[1][k] if n_p > 1 else np.full(n_p, np.inf)
            lim = ratio * dik + margin_px
            acc = mutual & (dik < gate) & (r2 > lim) & (c2 > lim)
            bi, bk = prev_idx[acc], cur_idx[k[acc]]
            tid[t, bk] = tid[t - 1, bi]
            new_vel[bk] = (cen[t, bk] - cen[t - 1, bi]) / dt
            new_has[bk] = True
            linked[k[acc]] = True
            if acc.sum() < 2:  # bootstrap: the subject's motion as the median nearest displacement
                nn = d_still.argmin(axis=1)
                disp = (c[nn] - p) / dt
                body_v = np.sort(disp, axis=0)[len(disp) // 2]
        n_lk = int(linked.sum())
        if n_lk >= 2:  # upper median (np.median costs more than the rest of the step)
            body_v = np.sort(new_vel[new_has], axis=0)[n_lk // 2]
        fresh = cur_idx[~linked]
        tid[t, fresh] = nxt + np.arange(len(fresh))
        nxt += len(fresh)
        vel, has_v, prev_idx = new_vel, new_has, cur_idx
    return tid


def _ref_extend_labels(lab: np.ndarray, cen: np.ndarray, ok: np.ndarray, time_s: np.ndarray, gate_px: float = 8.0,
                  ratio: float = 2.0, margin_px: float = 2.0, max_dt_s: float = 0.1) -> np.ndarray:
    """Labels (T, L) carried across tracklet breaks in the image, forward then backward in time.

    Where label j is held in frames t-2 and t-1 but in no candidate of frame t, the candidate of
    frame t nearest the label's constant-velocity prediction (px) takes it when it holds no label,
    lies within ``gate_px`` and every other candidate of the frame lies farther than ``ratio`` x
    its distance + ``margin_px`` (the test :func:`link_tracklets` makes, but against the label's
    own track: a tracklet broken where two markers passed each other, or a marker the per-frame
    labeller missed for a few frames, keeps its label). Frames more than ``max_dt_s`` apart are
    not bridged. Returns the new labels; the input is not changed.
    """
    out = np.array(lab, np.int64, copy=True)
    cen = np.asarray(cen, np.float64)
    ok = np.asarray(ok, bool)
    for rev in (False, True):
        lb = out[::-1] if rev else out  # a view: the backward pass writes into ``out``
        cc = cen[::-1] if rev else cen
        oo = ok[::-1] if rev else ok
        ts = -np.asarray(time_s, np.float64)[::-1] if rev else np.asarray(time_s, np.float64)
        t_n = lb.shape[0]
        for t in range(2, t_n):
            miss = np.flatnonzero((lb[t] < 0) & (lb[t - 1] >= 0) & (lb[t - 2] >= 0))
            if len(miss) == 0:
                continue
            dt1, dt0 = ts[t] - ts[t - 1], ts[t - 1] - ts[t - 2]
            if not (0 < dt1 <= max_dt_s and 0 < dt0 <= max_dt_s):
                continue
            cand = np.flatnonzero(oo[t])
            if len(cand) == 0:
                continue
            held = np.isin(cand, lb[t])
            for j in miss:
                p1, p0 = cc[t - 1, lb[t - 1, j]], cc[t - 2, lb[t - 2, j]]
                q = p1 + (p1 - p0) * (dt1 / dt0)
                d = np.hypot(cc[t, cand, 0] - q[0], cc[t, cand, 1] - q[1])
                i = int(np.argmin(d))
                rest = np.delete(d, i)
                if held[i] or d[i] >= gate_px or (len(rest) and rest.min() <= ratio * d[i] + margin_px):
                    continue
                lb[t, j] = cand[i]
                held[i] = True
    return out


def _walk(seed: int, t_n: int = 60, b_n: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Markers moving at constant velocity with noise, dropouts, a dropped frame and clutter."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(20, 400, (b_n, 2))
    vel = rng.normal(0, 60, (b_n, 2)) * (rng.random((b_n, 1)) > 0.3)
    time_s = np.arange(t_n) / 30.0
    time_s[t_n // 2:] += 1 / 30.0  # a dropped frame
    cen = start[None] + vel[None] * time_s[:, None, None] + rng.normal(0, 0.4, (t_n, b_n, 2))
    cen = cen[:, rng.permutation(b_n)]
    ok = rng.random((t_n, b_n)) > 0.15
    cen[~ok] = np.nan
    return cen, ok, time_s, rng.integers(-1, b_n, (t_n, 14))


@pytest.mark.parametrize("seed", range(6))
def test_link_tracklets_equals_reference(seed) -> None:
    cen, ok, time_s, _ = _walk(seed)
    hint = np.where(np.random.default_rng(seed).random(cen.shape[:2])[..., None] > 0.5, 30.0, np.nan) * np.ones(2)
    for hv in (None, hint):
        assert np.array_equal(link_tracklets(cen, ok, time_s, hint_vel=hv), _ref_link_tracklets(cen, ok, time_s, hint_vel=hv))


@pytest.mark.parametrize("seed", range(6))
def test_extend_labels_equals_reference(seed) -> None:
    cen, ok, time_s, _ = _walk(seed)
    tid = link_tracklets(cen, ok, time_s)
    # labels from the tracklets (one label per long tracklet), with holes punched in
    rng = np.random.default_rng(seed)
    lab = np.full((cen.shape[0], 14), -1)
    for j in range(14):
        slot = j % cen.shape[1]
        lab[:, j] = np.where(ok[:, slot] & (rng.random(cen.shape[0]) > 0.2), slot, -1)
    got = extend_labels(lab, cen, ok, time_s)
    assert np.array_equal(got, _ref_extend_labels(lab, cen, ok, time_s))
    assert ((got >= 0) & (lab < 0)).sum() > 20 and tid.max() > 50  # labels were carried, tracklets broke


# ---- the joint upper-body and foot labelling of subject-model 1.11 as first written: every term on
# the (F, M) arrays of combinations (now per candidate or pair, then gathered); ``shared`` ignored
def _ref111_label_upper_joint_batch(fc: np.ndarray, model: dict[str, Any], w_mid: float, gate_m: float,
                            lateral_scale_m: float = 0.06, none_cost: float = 1.5, lateral_cap: float = 1.0
                            ) -> np.ndarray:
    """:func:`label_upper_joint` for F frames with k >= 1 upper-body candidates each (fc (F, k, 3)).

    Frames whose candidates have the same gated label options share one table of combinations
    and are scored together, each exactly as :func:`label_upper_joint` scores it alone (the same
    operations per element); batching only removes the per-frame numpy overhead. Returns the
    labels (F, k) (-1 = none).
    """
    n_f, k = fc.shape[:2]
    out = np.empty((n_f, k), np.int64)
    hexp = np.array([model["heights_m"][j] for j in UPPER] * 2)
    near = np.abs(fc[..., 2][..., None] - hexp) <= gate_m  # (F, k, 8) labels within the gate
    groups: dict[bytes, list[int]] = {}  # frames by their (k, 8) option mask
    for i in range(n_f):
        groups.setdefault(near[i].tobytes(), []).append(i)
    for members in groups.values():
        idx = np.array(members)
        options = tuple((-1, *np.flatnonzero(row).tolist()) for row in near[members[0]])
        tab = _injective_combos(options)
        used = tab["used"]
        h, w = fc[idx, :, 2], fc[idx, :, 1]
        hl, left = hexp[tab["lab"]], tab["left"]
        cost = sum_columns([np.where(used[None, :, i], np.abs(h[:, None, i] - hl[None, :, i]) / 0.05, none_cost)
                             for i in range(k)])
        lat_l = np.minimum(np.maximum(w_mid - w, 0) / lateral_scale_m, lateral_cap)
        lat_r = np.minimum(np.maximum(w - w_mid, 0) / lateral_scale_m, lateral_cap)
        # capped: a marker seen through a gap between the legs carries the nearer leg's depth
        cost += sum_columns([used[None, :, i] * np.where(left[None, :, i], lat_l[:, None, i], lat_r[:, None, i])
                              for i in range(k)])
        sag = fc[idx][..., [0, 2]]
        d = np.zeros((len(idx), k + 1, k + 1))
        d[:, :k, :k] = np.linalg.norm(sag[:, :, None, :] - sag[:, None, :, :], axis=-1)
        rows = np.arange(len(idx))[:, None]
        for key, ia, ib, both in tab["pairs"]:
            dm = model[key]
            cost += both * (np.minimum(np.abs(take_pixels(d, rows, ia[None], ib[None]) - dm) / (0.25 * dm), 2.0) - 1.0)
        out[idx] = tab["combos"][np.argmin(cost, axis=1)]
    return out



def _ref111_label_feet_batch(fc: np.ndarray, model: dict[str, Any], w_mid: np.ndarray, knee_r: np.ndarray,
                     knee_l: np.ndarray, lateral_scale_m: float = 0.04, far_lateral_cost: float = 1.0,
                     lateral_cap: float = float("inf"), prior: np.ndarray | None = None,
                     toe_behind_cost: float = 0.0,
                     fc_labels: np.ndarray | None = None,
                     heel_knee_cost: float = 0.0, shared: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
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
    times its knee-heel misfit ``|d - KH| / (0.1 KH)`` (:func:`heel_knee_distance`) where the knee
    is known, as the ankle label pays its shank misfit; 0 = version 1.10 (leaving the ankle label
    empty and calling the ankle marker the heel escaped the shank term). Returns labels (F, k) and
    best costs (F,).
    """
    n_f, k = fc.shape[:2]
    tab = _foot_maps(k)
    maps, inv = tab["maps"], tab["inv"]
    hexp = np.array([model["heights_m"][j] for j in (4, 5, 6)] * 2)
    w, h = fc[..., 1], fc[..., 2]
    # per-candidate terms: height prior (soft: the foot rotates) and lateral side
    hm, side, lateral = hexp[maps], tab["side"], tab["lateral"]
    if fc_labels is None:
        cost = sum_columns([np.abs(h[:, None, i] - hm[None, :, i]) / 0.08 for i in range(k)])
    else:
        fl = np.asarray(fc_labels, np.float64)
        cost = sum_columns([np.abs(fl[:, i, :, 2][:, maps[:, i]] - hm[None, :, i]) / 0.08 for i in range(k)])
    lat_r = np.minimum(np.maximum(w - w_mid[:, None], 0) / lateral_scale_m, lateral_cap)
    lat_l = np.minimum(np.maximum(w_mid[:, None] - w, 0) / lateral_scale_m, lateral_cap)
    cost += sum_columns([np.where(side[None, :, i], lat_l[:, None, i], lat_r[:, None, i]) * lateral[None, :, i]
                          for i in range(k)])
    cost += far_lateral_cost * tab["far_lateral"]
    if prior is not None:
        cost += prior[:, np.arange(k)[None, :], maps].sum(axis=2)
    # pairwise sagittal triangle terms (a padded candidate k stands for "unused")
    if fc_labels is None:
        sag = fc[..., [0, 2]]
        d = np.zeros((n_f, k + 1, k + 1))
        d[:, :k, :k] = np.linalg.norm(sag[:, :, None, :] - sag[:, None, :, :], axis=-1)
        fpad = np.concatenate([fc[..., 0], np.zeros((n_f, 1))], axis=1)
    else:  # (F, k + 1, 6, 2) sagittal position of each candidate on each label's plane
        sag_l = np.concatenate([fl[..., [0, 2]], np.zeros((n_f, 1, 6, 2))], axis=1)
        fpad_l = sag_l[..., 0]
    inv_p = np.where(inv >= 0, inv, k)
    used = inv >= 0
    rows = np.arange(n_f)[:, None]
    pair_model = {(0, 1): model["AH"], (0, 2): model["AT"], (1, 2): model["HT"]}
    for s0, knee in ((0, knee_r), (3, knee_l)):
        for (a, b), dm in pair_model.items():
            both = used[:, s0 + a] & used[:, s0 + b]
            if fc_labels is not None:  # candidate i on label a's plane to candidate j on label b's
                d = np.linalg.norm(sag_l[:, :, None, s0 + a] - sag_l[:, None, :, s0 + b], axis=-1)
            dd = take_pixels(d, rows, inv_p[None, :, s0 + a], inv_p[None, :, s0 + b])
            # a fitting pair earns up to -1, a misfit costs up to +1: triangles are kept together
            cost += both * (np.minimum(np.abs(dd - dm) / (0.25 * dm), 2.0) - 1.0)
        ia, ih, it = inv_p[:, s0], inv_p[:, s0 + 1], inv_p[:, s0 + 2]
        if fc_labels is None:
            fa, fh, ft = fpad[:, ia], fpad[:, ih], fpad[:, it]
        else:
            fa, fh, ft = fpad_l[:, ia, s0], fpad_l[:, ih, s0 + 1], fpad_l[:, it, s0 + 2]
        cost += 5.0 * (used[:, s0 + 1] & used[:, s0 + 2] & (fh > ft))  # heel behind toe
        cost += 3.0 * (used[:, s0 + 1] & used[:, s0] & (fh > fa))  # heel behind ankle
        if toe_behind_cost:
            cost += toe_behind_cost * (used[:, s0 + 2] & used[:, s0] & (ft < fa))  # toe ahead
        has = np.isfinite(knee).all(axis=1)
        if has.any() and model.get("KA"):
            ank = sag if fc_labels is None else sag_l[:, :k, s0]  # the ankle's plane
            dk = np.concatenate([np.linalg.norm(ank[has] - knee[has][:, None, :], axis=-1),
                                 np.full((int(has.sum()), 1), model["KA"])], axis=1)
            cost[has] += used[:, s0] * np.abs(dk[:, ia] - model["KA"]) / (0.1 * model["KA"])
            if heel_knee_cost:
                # a heel without its ankle is tied to the shank through the knee alone: without
                # this a present ankle called "heel" escaped the shank term the ankle label pays
                kh = heel_knee_distance(model)
                hee = sag if fc_labels is None else sag_l[:, :k, s0 + 1]  # the heel's plane
                dh = np.concatenate([np.linalg.norm(hee[has] - knee[has][:, None, :], axis=-1),
                                     np.full((int(has.sum()), 1), kh)], axis=1)
                alone = used[:, s0 + 1] & ~used[:, s0]
                cost[has] += heel_knee_cost * alone * np.abs(dh[:, ih] - kh) / (0.1 * kh)
    best = np.argmin(cost, axis=1)
    return maps[best], cost[np.arange(n_f), best]


def _foot_inputs(k: int, f_n: int = 30, seed: int = 0):
    rng = np.random.default_rng(seed + 40 + k)
    fc = np.stack([rng.uniform(-0.3, 0.3, (f_n, k)), rng.normal(0.1, 0.1, (f_n, k)), rng.uniform(0, 0.12, (f_n, k))],
                  axis=-1)
    fl = fc[:, :, None, :] + rng.normal(0, 0.03, (f_n, k, 6, 3))  # on each label's plane
    w_mid = rng.normal(0.1, 0.05, f_n)
    knee_r = np.where(rng.random((f_n, 1)) > 0.3, rng.normal([0.0, 0.5], 0.05, (f_n, 2)), np.nan)
    knee_l = np.where(rng.random((f_n, 1)) > 0.3, rng.normal([0.0, 0.5], 0.05, (f_n, 2)), np.nan)
    prior = rng.choice([0.0, -100.0, 100.0], (f_n, k, 6), p=[0.8, 0.1, 0.1])
    return fc, fl, w_mid, knee_r, knee_l, prior


@pytest.mark.parametrize("k", range(1, 9))
def test_label_upper_joint_batch_equals_111(k) -> None:
    """The per-candidate tables gathered per combination give 1.11's labels bit for bit."""
    rng = np.random.default_rng(60 + k)
    model = _model(rng)
    h = rng.choice([1.43, 0.91, 0.70, 0.50], (50, k)) + rng.normal(0, 0.04, (50, k))
    fc = np.stack([rng.uniform(-1, 1, (50, k)), rng.normal(0.1, 0.1, (50, k)), h], axis=-1)
    for w_mid, gate in ((0.1, 0.12), (0.0, 0.3)):
        got = label_upper_joint_batch(fc, model, w_mid, gate)
        assert np.array_equal(got, _ref111_label_upper_joint_batch(fc, model, w_mid, gate))


@pytest.mark.parametrize("k", range(1, 7))
def test_label_feet_batch_equals_111(k) -> None:
    """Labels and best costs of 1.11's label_feet_batch, bit for bit, with and without the label
    planes, the prior, the toe and heel-knee terms, knees known in all or some frames, and the
    lateral term shared by two calls."""
    fc, fl, w_mid, knee_r, knee_l, prior = _foot_inputs(k)
    model = {**_model(np.random.default_rng(0)), "KH": 0.45}
    all_known = np.broadcast_to(np.array([0.02, 0.48]), knee_r.shape)
    for kw in ({}, {"prior": prior, "toe_behind_cost": 2.0}, {"fc_labels": fl, "heel_knee_cost": 1.0},
               {"fc_labels": fl, "heel_knee_cost": 0.5, "toe_behind_cost": 0.7, "prior": prior},
               {"heel_knee_cost": 1.0, "far_lateral_cost": 0.3, "lateral_cap": 2.0}):
        for kr, kl in ((knee_r, knee_l), (all_known, knee_l), (knee_r * np.nan, all_known)):
            want = _ref111_label_feet_batch(fc, model, w_mid, kr, kl, **kw)
            got = label_feet_batch(fc, model, w_mid, kr, kl, **kw)
            assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    shared: dict = {}
    for kw in ({}, {"fc_labels": fl, "heel_knee_cost": 1.0}):  # label_frames' two labellings
        want = _ref111_label_feet_batch(fc, model, w_mid, knee_r, knee_l, toe_behind_cost=1.0, **kw)
        got = label_feet_batch(fc, model, w_mid, knee_r, knee_l, toe_behind_cost=1.0, shared=shared, **kw)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    assert "lateral" in shared


@pytest.mark.parametrize("spec", [{"pattern": "healthy", "seed": 11, "n_strides": 2},
                                  {"pattern": "hemiparetic", "seed": 11, "n_strides": 2,
                                   "camera": {"distance_m": 3.0}}])
def test_subject_model_equals_111_labelling(simulated_walk, monkeypatch, spec) -> None:
    """A simulated walk: the stage's markers with the rewritten labellers are those of 1.11's."""
    from kinegait.stages.common import foot_model
    from kinegait.stages.identify import subject_model as sm

    walk = simulated_walk(**spec)

    def markers():
        # without 1.17's far-shoulder heights (h_far), 1.29's per-frame midplane, 1.31's image-edge zones and
        # 1.34's near-foot boundary, which 1.11's labellers have no term for (the reference as first written, not
        # adapted to them)
        cfg = {"far_shoulder_plane_m": 0.0, "midline_drift": False, "border_foot_cost": 0.0,
               "foot_plane_boundary": False}
        return sm.SubjectModel(cfg).run(walk["ctx"], frames=walk["frames"], blobs=walk["blobs"],
                                                               scene=walk["scene"])["markers"]

    def ref_upper(*args, h_far=None, **kwargs):
        assert h_far is None
        return _ref111_label_upper_joint_batch(*args, **kwargs)

    def ref_feet(*args, edge_zones=None, edge_cost=0.0, w_near=None, **kwargs):
        assert edge_zones is None
        assert w_near is None or np.array_equal(w_near, args[2])  # the near foot's boundary is the far foot's
        return _ref111_label_feet_batch(*args, **kwargs)

    got = markers()
    monkeypatch.setattr(foot_model, "label_feet_batch", ref_feet)  # where label_all_feet looks it up
    monkeypatch.setattr(sm, "label_upper_joint_batch", ref_upper)
    want = markers()
    assert (got.labels, got.gaps) == (want.labels, want.gaps)
    for key in ("centroid_px", "position_m", "confidence", "valid"):
        assert np.array_equal(getattr(got, key), getattr(want, key), equal_nan=True), key
    assert np.isfinite(got.position_m).any(axis=-1).sum() > 500  # the walk was labelled


def test_sorted_windows_equal_window_order_and_sorted_valid() -> None:
    """One masking for the order and the sorted depths: the same arrays as the two functions, and the
    histogram depths given the sorted depths equal those that sort them again."""
    rng = np.random.default_rng(3)
    vals = np.round(rng.normal(2500, 60, (300, 121)))  # whole mm: many ties
    vals[rng.random(vals.shape) < 0.3] = np.nan
    vals[:5] = np.nan  # windows without a valid pixel
    rel = rng.random(vals.shape)
    order, (srt, cnt) = sorted_windows(vals)
    ref_srt, ref_cnt = sorted_valid(vals, window_order(vals))
    assert np.array_equal(order, window_order(vals))
    assert np.array_equal(srt, ref_srt) and np.array_equal(cnt, ref_cnt)
    for q in (None, 0.1):
        got = histogram_depths(vals, rel, near_quantile=q, order=order, sorted_vals=srt)
        want = histogram_depths(vals, rel, near_quantile=q)
        assert all(np.array_equal(g, w, equal_nan=True) for g, w in zip(got, want, strict=True))
        assert np.isfinite(got[0][5:]).all() and np.isnan(got[0][:5]).all()


@pytest.mark.parametrize("hm", [0, 3, 12])
def test_square_windows_equal_clipped_pixel_gathering(hm) -> None:
    """Windows copied as blocks (inside the image) or gathered (at its border, edge pixels repeated)
    are the pixels take_pixels gathers at the clipped indices: stacks, strided crops, one image,
    and images smaller than a window."""
    rng = np.random.default_rng(hm)
    full = rng.integers(0, 4500, (6, 60, 80)).astype(np.uint16)
    off = np.arange(-hm, hm + 1)
    for stack in (full, full[:, 5:50, 3:77], full[2], full[:, :7, :9]):
        h, w = stack.shape[-2:]
        n = 40
        cv, cu = rng.integers(-2, h + 2, n), rng.integers(-2, w + 2, n)
        cv[:3], cu[:3] = 0, w - 1  # on the border
        fi = rng.integers(0, 6, n) if stack.ndim == 3 else None
        vv = np.clip(cv[:, None, None] + off[None, :, None], 0, h - 1)
        uu = np.clip(cu[:, None, None] + off[None, None, :], 0, w - 1)
        want = take_pixels(stack, None if fi is None else fi[:, None, None], vv, uu)
        got = square_windows(stack, fi, cv, cu, hm)
        assert got.dtype == stack.dtype and np.array_equal(got, want)


def test_block_windows_by_stored_chunk_equal_one_crop(tmp_path) -> None:
    """identify's restoration windows gathered stored chunk by stored chunk (views of the decoded
    chunks) are those of one crop of the block's frames (a copy), bit for bit."""
    from kinegait.stages.common.depth_restore import _block_windows

    from kinegait.store import TrialStore
    from kinegait.trial import TrialInfo

    rng = np.random.default_rng(5)
    depth = (rng.integers(500, 4500, (70, 60, 80)) * (rng.random((70, 60, 80)) > 0.2)).astype(np.uint16)
    with TrialStore.create(tmp_path / "t.zarr", TrialInfo(trial_id="t", width=80, height=60)) as st:
        st.frames_writer(60, 80).append(np.zeros_like(depth), depth, np.arange(70, dtype=np.int64) * 33_333)
    stack = TrialStore.open(tmp_path / "t.zarr").read_frames().depth
    fi = rng.integers(0, 64, 50)  # frames 0..63 of the block 3..67: across two stored chunk bounds
    uv = np.c_[rng.uniform(10, 70, 50), rng.uniform(10, 50, 50)]
    half = rng.integers(2, 7, 50)
    crop = (4, 58, 6, 78)
    got = _block_windows(stack, 3, 67, crop, fi, uv, half, 6, 1.0, None)
    want = _block_windows(np.asarray(stack), 3, 67, crop, fi, uv, half, 6, 1.0, None)
    assert np.array_equal(got[0], want[0], equal_nan=True) and np.array_equal(got[1], want[1])
