"""One pipeline spec (`source: recording`) reads every format through the runner; `replay` too."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from kinegait.stages.common.recording import kinect_like_frames
from kinegait.stages.source.frame_dir import write_frame_dir
from kinegait.stages.source.rosbag import write_kinect2_bag

from kinegait.cohort import TrialInput
from kinegait.runner import RunOptions, run_pipeline
from kinegait.spec import pipeline_from_dict
from kinegait.store import TrialStore


def spec(source: str, **cfg) -> dict:
    return {"kinegait": 1, "name": "rec", "stages": {
        "src": {"use": source, **({"with": cfg} if cfg else {})},
        "detect": {"use": "kg-bright"},
        "ident": {"use": "kg-collect"},
        "gait": {"use": "kg-summary"},
    }}


@pytest.mark.slow
def test_one_spec_reads_every_format(tmp_path: Path) -> None:
    ir, depth, ts = kinect_like_frames(8, seed=1)
    inputs = [write_frame_dir(tmp_path / "walk_fd", ir, depth, ts),
              write_kinect2_bag(tmp_path / "walk_bag.bag", ir, depth, ts, transport="tiff"),
              write_kinect2_bag(tmp_path / "walk_ros2", ir, depth, ts, ros=2, transport="compressedDepth")]
    for source in ("recording", "replay"):
        out = tmp_path / f"out-{source}"
        cfg = {"speed": 0.0} if source == "replay" else {}
        res = run_pipeline(pipeline_from_dict(spec(source, **cfg)), [TrialInput(str(p)) for p in inputs],
                           RunOptions(out_dir=out))
        assert not res.failures, res.failures
        for p in inputs:
            store = TrialStore.open(out / f"{p.name.split('.')[0]}.zarr")
            np.testing.assert_array_equal(store.read_frames(lazy=False).ir, ir)
            assert store.provenance("gait") is not None
