"""Metric-set helpers (the metric sets themselves are plugins, e.g. ``kinegait.stages.common.gait_metrics``).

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

from kinegait.artifacts import Artifact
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
