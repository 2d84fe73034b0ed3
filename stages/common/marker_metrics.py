"""The generic ``markers`` metric set (entry-point group ``kinegait.metrics``): marker position
error against the simulator's ``truth/marker_position_m`` (camera frame, m), or the difference
from the base variant where a trial has no truth. Works with any pipeline producing Markers.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from kinegait.stages.common.zarr_nodes import group_at, list_attr, read_array

from kinegait.ablate_metrics import read_output
from kinegait.artifacts import Markers
from kinegait.store import TrialStore


def truth_positions(store: TrialStore, labels: list[str]) -> np.ndarray | None:
    """Truth marker positions (frame, marker, 3) in ``labels`` order (NaN where unknown), or None."""
    if "truth" not in store.root:
        return None
    g = group_at(store.root, "truth")
    if "marker_position_m" not in g:
        return None
    tl = list_attr(g, "labels", [])
    pos = read_array(g, "marker_position_m", np.float64)
    out = np.full((pos.shape[0], len(labels), 3), np.nan)
    for j, lab in enumerate(labels):
        if lab in tl:
            out[:, j] = pos[:, tl.index(lab)]
    return out


def rms(d: np.ndarray) -> float | None:
    """Root mean square of the Euclidean norms of the finite rows of ``d`` (..., 3)."""
    n = np.linalg.norm(d, axis=-1)
    n = n[np.isfinite(n)]
    return float(np.sqrt(np.mean(n**2))) if n.size else None


def found_fraction(m: Markers) -> float:
    pos = np.asarray(m.position_m)
    return float(np.isfinite(pos).all(axis=-1).mean()) if pos.size else 0.0


def _markers(store: TrialStore, node: str) -> Markers:
    """``node``'s ``markers`` output."""
    out = read_output(store, node, "markers")
    if not isinstance(out, Markers):
        raise TypeError(f"node {node!r}: its markers output is a {type(out).__name__}, expected Markers")
    return out


def marker_metrics(store: TrialStore, nodes: dict[str, str], reference_nodes: dict[str, str] | None = None,
                   **params: Any) -> list[dict[str, Any]]:
    """Generic marker metrics: RMSE against ``truth/marker_position_m`` (m) when the trial has it,
    otherwise the RMS position difference (m) and found-fraction difference against the base variant."""
    if params:
        raise TypeError(f"the markers metric set takes no parameters (got {sorted(params)})")
    if "markers" not in nodes:
        raise KeyError("the markers metric set needs a node producing markers")
    m = _markers(store, nodes["markers"])
    truth = truth_positions(store, list(m.labels))
    if truth is not None and truth.shape[0] == m.position_m.shape[0]:
        err = rms(np.asarray(m.position_m) - truth)
        return [{"metric": "marker_rmse_m", "value": err, "reference": "truth", "unit": "m"},
                {"metric": "found_fraction", "value": found_fraction(m), "reference": "truth", "unit": "1",
                 "measured": found_fraction(m), "expected": float(np.isfinite(truth).all(axis=-1).mean())}]
    if reference_nodes is None:
        return []  # the base variant without truth is the reference itself
    b = _markers(store, reference_nodes["markers"])
    common = [lab for lab in m.labels if lab in b.labels]
    pm = np.asarray(m.position_m)[:, [m.labels.index(c) for c in common]]
    pb = np.asarray(b.position_m)[:, [b.labels.index(c) for c in common]]
    n = min(pm.shape[0], pb.shape[0])
    return [{"metric": "marker_rms_diff_m", "value": rms(pm[:n] - pb[:n]), "reference": "base", "unit": "m"},
            {"metric": "found_fraction_diff", "value": found_fraction(m) - found_fraction(b), "reference": "base",
             "unit": "1"}]
