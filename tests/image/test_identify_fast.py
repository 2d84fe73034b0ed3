"""subject-model speed-ups keep the labels: the rewritten sums and minima give the same floats
as the expressions they replace (the reference forms are written out here)."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.identify.subject_model import STATURE_FRACTIONS, UPPER, _sum_columns, fit_stature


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
