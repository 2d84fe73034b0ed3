"""Metric-set helpers and the generic ``markers`` metric set (works with any pipeline that
produces :class:`~kinegait.artifacts.Markers`).

A metric set is a function registered in the ``kinegait.metrics`` entry-point group::

    def my_metrics(store: TrialStore, nodes: dict[str, str], reference_nodes: dict[str, str] | None = None,
                   **params) -> list[dict]

``nodes`` maps a role (an artifact type name such as ``markers``, ``events``, ``gait``, or a
name given in the spec's ``metrics.nodes``) to the node id of the variant being measured;
``reference_nodes`` are the base variant's nodes (None when measuring the base variant
itself). Each returned row is ``{metric, value, reference, unit}`` plus optional ``measured``
and ``expected`` (for Bland-Altman plots); ``reference`` is ``truth`` when the trial has ground
truth (the simulator's ``truth/`` group) and ``base`` when the value compares with the base
variant. Lower is better for errors; say so in the metric's name (``..._abs_error_m``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from kinegait.artifacts import Artifact, Markers
from kinegait.registry import registry
from kinegait.store import StoreError, TrialStore


def read_output(store: TrialStore, node: str, type_name: str) -> Artifact:
    """The product of ``node`` whose port has artifact type ``type_name`` (e.g. ``markers``)."""
    prov = store.provenance(node)
    if prov is None:
        # a source's outputs are not products: load them the way the runner does
        src = store.info.source if isinstance(store.info.source, dict) else {}
        scls, _ = registry.try_get(str(src.get("plugin", "")))
        if scls is not None:
            for port, spec in scls.outputs.items():
                if spec.type.type_name == type_name:
                    return scls(scls.Config(**src.get("config", {}))).load(store)[port]  # type: ignore[attr-defined]
        raise StoreError(f"{store.path}: no complete product of node {node!r}")
    cls = registry.get(prov["plugin"])
    for port, spec in cls.outputs.items():
        if spec.type.type_name == type_name:
            return store.read_product(node, port, spec.type)
    raise StoreError(f"{store.path}: node {node!r} ({prov['plugin']}) has no {type_name} output")


def truth_positions(store: TrialStore, labels: list[str]) -> np.ndarray | None:
    """Truth marker positions (frame, marker, 3) in ``labels`` order (NaN where unknown), or None."""
    if "truth" not in store.root:
        return None
    g = store.root["truth"]
    if "marker_position_m" not in g:
        return None
    tl = list(g.attrs.get("labels", []))
    pos = np.asarray(g["marker_position_m"][...], dtype=np.float64)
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


def marker_metrics(store: TrialStore, nodes: dict[str, str], reference_nodes: dict[str, str] | None = None,
                   **params: Any) -> list[dict[str, Any]]:
    """Generic marker metrics: RMSE against ``truth/marker_position_m`` (m) when the trial has it,
    otherwise the RMS position difference (m) and found-fraction difference against the base variant."""
    if params:
        raise TypeError(f"the markers metric set takes no parameters (got {sorted(params)})")
    if "markers" not in nodes:
        raise KeyError("the markers metric set needs a node producing markers")
    m: Markers = read_output(store, nodes["markers"], "markers")  # type: ignore[assignment]
    truth = truth_positions(store, list(m.labels))
    if truth is not None and truth.shape[0] == m.position_m.shape[0]:
        err = rms(np.asarray(m.position_m) - truth)
        return [{"metric": "marker_rmse_m", "value": err, "reference": "truth", "unit": "m"},
                {"metric": "found_fraction", "value": found_fraction(m), "reference": "truth", "unit": "1",
                 "measured": found_fraction(m), "expected": float(np.isfinite(truth).all(axis=-1).mean())}]
    if reference_nodes is None:
        return []  # the base variant without truth is the reference itself
    b: Markers = read_output(store, reference_nodes["markers"], "markers")  # type: ignore[assignment]
    common = [lab for lab in m.labels if lab in b.labels]
    pm = np.asarray(m.position_m)[:, [m.labels.index(c) for c in common]]
    pb = np.asarray(b.position_m)[:, [b.labels.index(c) for c in common]]
    n = min(pm.shape[0], pb.shape[0])
    return [{"metric": "marker_rms_diff_m", "value": rms(pm[:n] - pb[:n]), "reference": "base", "unit": "m"},
            {"metric": "found_fraction_diff", "value": found_fraction(m) - found_fraction(b), "reference": "base",
             "unit": "1"}]
