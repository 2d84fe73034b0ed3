"""End to end through the runner: simulated trial -> walkway-roi -> kernel-cluster -> subject-model."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from kinegait.cohort import TrialInput
from kinegait.runner import RunOptions, run_pipeline
from kinegait.spec import pipeline_from_dict
from kinegait.store import TrialStore

SPEC = {
    "kinegait": 1,
    "name": "image-stages",
    "stages": {
        "source": {"use": "simulated"},
        "clean": {"use": "walkway-roi"},
        "detect": {"use": "kernel-cluster"},
        "identify": {"use": "subject-model"},
    },
}


@pytest.mark.slow
def test_image_stages_on_a_simulated_trial(tmp_path: Path) -> None:
    trial = tmp_path / "walk.sim.yaml"
    trial.write_text(yaml.safe_dump({"pattern": "healthy", "seed": 4, "n_strides": 1, "subject": "S1"}))
    res = run_pipeline(pipeline_from_dict(SPEC), [TrialInput(str(trial))], RunOptions(out_dir=tmp_path / "out"))
    assert not res.failures, res.failures
    stores = list((tmp_path / "out").rglob("*.zarr"))
    assert len(stores) == 1
    st = TrialStore.open(stores[0])
    scene = st.read_product("clean", "scene")
    assert scene.params["corners_source"] == "calibration" and len(scene.params["static_reflectors_px"]) >= 1
    blobs = st.read_product("detect", "blobs")
    markers = st.read_product("identify", "markers")
    g = st.group("truth")
    tp = np.asarray(g["marker_px"])
    vis = np.asarray(g["visibility"]) == 0
    n = tp.shape[0]
    assert blobs.centroid_px.shape[0] == n and markers.position_m.shape == (n, 14, 3)
    err = np.linalg.norm(np.asarray(markers.centroid_px) - tp, axis=-1)
    correct = vis & (err < 2)
    assert correct.sum() / vis.sum() > 0.9
    e3 = np.linalg.norm(np.asarray(markers.position_m) - np.asarray(g["marker_position_m"]), axis=-1)[correct]
    assert np.median(e3) < 0.015
    # no distractor is labelled
    dist = np.asarray(g["distractor_px"])
    c = np.asarray(markers.centroid_px)
    d = np.linalg.norm(c[:, :, None, :] - dist[None, None], axis=-1)
    assert not (np.nan_to_num(d, nan=np.inf) < 3).any()
