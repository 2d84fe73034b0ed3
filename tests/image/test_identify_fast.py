"""subject-model speed-ups keep the labels: the rewritten sums and minima give the same floats
as the expressions they replace (the reference forms are written out here)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from kinegait.stages.identify.subject_model import (
    STATURE_FRACTIONS,
    UPPER,
    _foot_maps,
    _injective_combos,
    _sum_columns,
    fit_stature,
    label_feet_batch,
    label_upper_joint_batch,
)


@pytest.mark.parametrize("k", range(1, 10))
def test_sum_columns_equals_numpy_sum(k) -> None:
    """Bit for bit the reduction over a last axis of length k (numpy sums < 8 elements in order)."""
    rng = np.random.default_rng(k)
    x = rng.random((30, 200, k)) * 10.0 ** rng.uniform(-4, 4, (30, 200, k))
    assert np.array_equal(_sum_columns([x[..., i] for i in range(k)]), x.sum(axis=2))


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
    from kinegait.stages.identify.subject_model import height_modes_to_labels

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
