"""Fixtures shared by the image-stage tests: simulated walks, cleaned and detected once per session."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from kinegait.stages.clean.walkway_roi import WalkwayRoi
from kinegait.stages.detect.kernel_cluster import KernelCluster

from kinegait.artifacts import Frames
from kinegait.stage import StageContext
from kinegait.store import TrialStore


@pytest.fixture(scope="session")
def simulated_walk(tmp_path_factory) -> Callable[..., dict[str, Any]]:
    """``simulated_walk(**spec)``: a walk of the project's simulator (``simulate_trial`` spec), its
    frames in memory, the walkway scene (``clean=``: a walkway-roi config, default the stage's
    defaults) and kernel-cluster blobs, and its truth: ``ctx``, ``frames``, ``scene``, ``blobs``,
    ``px`` (T, 14, 2), ``pos`` (T, 14, 3) m, ``vis`` (T, 14). Tests asking for the same spec share
    one simulation (and, with the same ``clean``, one scene)."""
    from kinegait.stages.source.simulated import simulate_trial

    walks: dict[str, dict[str, Any]] = {}
    made: dict[str, dict[str, Any]] = {}

    def make(clean: dict[str, Any] | None = None, **spec: Any) -> dict[str, Any]:
        key = json.dumps(spec, sort_keys=True)
        if key not in walks:
            path = tmp_path_factory.mktemp("walk") / "walk.kgtrial"
            simulate_trial(path, spec)
            st = TrialStore.open(path)
            fr = st.read_frames()
            frames = Frames(ir=np.asarray(fr.ir), depth=np.asarray(fr.depth), timestamp_us=fr.timestamp_us)
            ctx = StageContext(trial=st.info, node="t", frames=range(frames.ir.shape[0]))
            g = st.group("truth")
            walks[key] = {"ctx": ctx, "frames": frames,
                          "px": np.asarray(g["marker_px"], np.float64),
                          "pos": np.asarray(g["marker_position_m"], np.float64),
                          "vis": np.asarray(g["visibility"]) == 0}
        full = json.dumps([spec, clean or {}], sort_keys=True)
        if full not in made:
            w = walks[key]
            scene = WalkwayRoi(clean or {}).run(w["ctx"], frames=w["frames"])["scene"]
            made[full] = {**w, "scene": scene,
                          "blobs": KernelCluster().run(w["ctx"], frames=w["frames"], scene=scene)["blobs"]}
        return made[full]

    return make
