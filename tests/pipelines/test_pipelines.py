"""pipelines/paper.yaml and pipelines/mocap.yaml: validation, and paper.yaml end to end on rendered frames."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from kinegait.spec import load_pipeline

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("name", ["paper", "mocap"])
def test_pipeline_validates(name: str) -> None:
    pipe = load_pipeline(REPO / "pipelines" / f"{name}.yaml")
    kinds = [pipe.nodes[n].plugin.kind for n in pipe.order]
    assert kinds[0] == "source" and kinds[-1] == "dispatch" and "fill" in kinds and "analyze" in kinds


def test_event_detector_is_swappable() -> None:
    for det in ("events-zeni", "events-desailly", "events-oconnor"):
        pipe = load_pipeline(REPO / "pipelines" / "paper.yaml", sets=[f"events.use={det}"])
        assert pipe.nodes["events"].plugin.name == det


@pytest.mark.slow
def test_paper_pipeline_on_rendered_frames(tmp_path) -> None:
    from kinegait.stages.commands.demo import write_synthetic_image_cohort

    from kinegait.cohort import TrialInput
    from kinegait.runner import RunOptions, run_pipeline

    (store,) = write_synthetic_image_cohort(tmp_path / "stores", 1, 1, duration_s=4.0, seed=2)
    res = run_pipeline(load_pipeline(REPO / "pipelines" / "paper.yaml"), [TrialInput(str(store))],
                       RunOptions(out_dir=tmp_path / "out"))
    assert not res.failures, res.failures
    rep = json.loads((tmp_path / "out" / "S01_T01" / "gait.json").read_text())
    import zarr

    truth_stride = zarr.open_group(str(store / "truth"), mode="r").attrs["stride_length_m"]
    assert len(rep["events"]) >= 6
    assert rep["summary"]["stride_length_m"]["mean"] == pytest.approx(truth_stride, rel=0.05)
