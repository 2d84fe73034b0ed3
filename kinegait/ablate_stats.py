"""Statistics of ablation results: per-variant summaries and paired comparisons against the base.

Rows are the tidy metric rows of :mod:`kinegait.ablate` (``trial, variant, metric, value,
reference, ...``).

* Summary per (variant, metric): n, mean, SD (n - 1), and the 95 % confidence interval of the
  mean from Student's t distribution.
* Paired comparison of each variant with the base variant per metric over the trials both
  have: differences d = variant - base, their mean, SD and 95 % CI, the Wilcoxon signed-rank
  test (scipy, two-sided, zero differences dropped, Wilcoxon 1945), the matched-pairs
  rank-biserial correlation r = (W+ - W-) / (W+ + W-) (Kerby 2014) and Cohen's d_z = mean / SD,
  with Holm's step-down correction over all comparisons (Holm 1979). Metrics measured against
  the base itself (reference ``base``) are already differences: they are tested against 0.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy import stats


def mean_ci(values: list[float] | np.ndarray, level: float = 0.95) -> tuple[float | None, float | None, float | None,
                                                                             float | None]:
    """(mean, SD, CI low, CI high) of ``values``; SD and CI are None below two values."""
    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if x.size == 0:
        return None, None, None, None
    m = float(x.mean())
    if x.size < 2:
        return m, None, None, None
    sd = float(x.std(ddof=1))
    half = float(stats.t.ppf(0.5 + level / 2, x.size - 1)) * sd / math.sqrt(x.size)
    return m, sd, m - half, m + half


def summarize_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One summary row per (variant, metric, reference) in first-seen order."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["variant"], r["metric"], r["reference"]), []).append(r)
    out = []
    for (variant, metric, ref), rs in groups.items():
        vals = [r["value"] for r in rs if r["value"] is not None]
        m, sd, lo, hi = mean_ci(vals)
        out.append({"variant": variant, "variant_label": rs[0].get("variant_label", ""), "metric": metric,
                    "reference": ref, "unit": rs[0].get("unit", ""), "n": len(vals), "mean": m, "sd": sd,
                    "ci_low": lo, "ci_high": hi})
    return out


def wilcoxon_signed_rank(d: np.ndarray) -> tuple[float | None, float | None, float | None]:
    """(W statistic, two-sided p, rank-biserial r) of paired differences ``d`` (zeros dropped)."""
    d = np.asarray(d, float)
    d = d[np.isfinite(d)]
    nz = d[d != 0]
    if nz.size == 0:
        return None, 1.0, 0.0  # identical results: no evidence of a difference
    ranks = stats.rankdata(np.abs(nz))
    w_plus = float(ranks[nz > 0].sum())
    w_minus = float(ranks[nz < 0].sum())
    r = (w_plus - w_minus) / (w_plus + w_minus)
    res = stats.wilcoxon(nz, zero_method="wilcox", alternative="two-sided")
    return float(res.statistic), float(res.pvalue), r


def holm(pvalues: list[float | None]) -> list[float | None]:
    """Holm-adjusted p-values (None stays None), monotone and capped at 1."""
    idx = [i for i, p in enumerate(pvalues) if p is not None]
    m = len(idx)
    out: list[float | None] = [None] * len(pvalues)
    running = 0.0
    for rank, i in enumerate(sorted(idx, key=lambda i: pvalues[i])):  # type: ignore[arg-type,return-value]
        adj = min(1.0, (m - rank) * float(pvalues[i]))  # type: ignore[arg-type]
        running = max(running, adj)
        out[i] = running
    return out


def compare_to_base(rows: list[dict[str, Any]], base: str, alpha: float = 0.05) -> list[dict[str, Any]]:
    """Paired comparisons of every variant with ``base`` per metric (see the module docstring)."""
    values: dict[tuple[str, str], dict[str, float]] = {}
    labels: dict[str, str] = {}
    refs: dict[str, str] = {}
    units: dict[str, str] = {}
    for r in rows:
        if r["value"] is None:
            continue
        values.setdefault((r["variant"], r["metric"]), {})[r["trial"]] = float(r["value"])
        labels[r["variant"]] = r.get("variant_label", "")
        refs[r["metric"]] = r["reference"]
        units[r["metric"]] = r.get("unit", "")
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    metrics = list(dict.fromkeys(r["metric"] for r in rows))
    out: list[dict[str, Any]] = []
    for v in variants:
        if v == base:
            continue
        for metric in metrics:
            mine = values.get((v, metric))
            if not mine:
                continue
            against_zero = refs.get(metric) == "base"
            ref = {} if against_zero else values.get((base, metric), {})
            trials = sorted(mine) if against_zero else sorted(set(mine) & set(ref))
            if not trials:
                continue
            d = np.array([mine[t] - (0.0 if against_zero else ref[t]) for t in trials])
            m, sd, lo, hi = mean_ci(d)
            w, p, rb = wilcoxon_signed_rank(d) if d.size >= 1 else (None, None, None)
            # d_z is undefined for (numerically) constant differences
            dz = None if sd is None or m is None or sd <= 1e-9 * max(abs(m), 1e-12) else m / sd
            out.append({"variant": v, "variant_label": labels.get(v, ""), "metric": metric,
                        "reference": refs.get(metric, ""), "unit": units.get(metric, ""),
                        "compared_to": "zero (already vs base)" if against_zero else base,
                        "n_pairs": int(d.size), "mean_diff": m, "sd_diff": sd, "ci_low": lo, "ci_high": hi,
                        "wilcoxon_w": w, "p": p, "rank_biserial": rb, "cohens_dz": dz})
    adj = holm([c["p"] for c in out])
    for c, a in zip(out, adj, strict=True):
        c["p_holm"] = a
        c["significant"] = bool(a is not None and a < alpha)
    return out
