"""The ablation's gait metrics count only the true events a side-view camera can see."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from kinegait.stages.common.gait_metrics import observable_events, truth_of
from kinegait.stages.source.simulated import simulate_trial

from kinegait.store import TrialStore

LABELS = ["L_HEE", "R_HEE", "L_TOE"]


def test_events_with_the_heel_outside_the_view_are_not_observable() -> None:
    t = np.arange(100) / 30.0
    vis = np.full((100, 3), 2, np.int8)
    vis[20:80, 0] = 0  # the left heel in view from 0.67 s to 2.63 s
    vis[:, 1] = 1  # the right heel occluded, but in view, throughout
    events = [{"side": "L", "kind": "heel_strike", "time_s": 0.1},
              {"side": "L", "kind": "toe_off", "time_s": 1.0},
              {"side": "L", "kind": "heel_strike", "time_s": 2.55},  # within 0.15 s of leaving
              {"side": "R", "kind": "heel_strike", "time_s": 2.0},
              {"side": "R", "kind": "toe_off", "time_s": 9.0}]  # after the recording: no frame near
    got = observable_events(events, vis, LABELS, t)
    assert [(e["side"], e["time_s"]) for e in got] == [("L", 1.0), ("R", 2.0)]


def test_truth_of_a_simulated_walk_drops_the_events_outside_the_image(tmp_path: Path) -> None:
    path = tmp_path / "walk.zarr"
    simulate_trial(path, {"pattern": "healthy", "seed": 3, "n_strides": 3})
    truth = truth_of(TrialStore.open(path))
    assert truth is not None
    assert 0 < len(truth["events"]) < len(truth["events_all"])
    assert all(e in truth["events_all"] for e in truth["events"])


def test_truth_of_is_read_once_per_trial_and_again_when_rewritten(tmp_path: Path, monkeypatch) -> None:
    """An ablation measures every variant of a trial against one truth: it is read once (cached
    per process) and read again when the trial's truth is rewritten; callers get their own copy."""
    import zarr
    from kinegait.stages.common import gait_metrics as gm

    path = tmp_path / "walk.zarr"
    simulate_trial(path, {"pattern": "healthy", "seed": 4, "n_strides": 2})
    reads = []
    real = gm._read_truth
    monkeypatch.setattr(gm, "_read_truth", lambda store: reads.append(store.path) or real(store))
    first = truth_of(TrialStore.open(path))
    assert first is not None and len(reads) == 1
    first["events"].clear()  # the caller's copy, not the cache
    again = truth_of(TrialStore.open(path))
    assert len(reads) == 1 and again is not None and len(again["events"]) > 0
    g = zarr.open_group(str(path / "truth"), mode="r+")
    g.attrs["events"] = list(g.attrs["events"])[:2]
    rewritten = truth_of(TrialStore.open(path))
    assert len(reads) == 2 and rewritten is not None and len(rewritten["events_all"]) == 2


def test_truth_steps_are_footprint_distances(tmp_path: Path) -> None:
    """The truth step of the ablation metrics is measured like the method and accuracy.py measure it:
    from the trailing heel where it landed to the leading heel where it lands; the simulator's
    distance at the leading heel strike (the trailing heel already risen) is kept beside it."""
    path = tmp_path / "walk.zarr"
    simulate_trial(path, {"pattern": "healthy", "seed": 5, "n_strides": 3})
    st = TrialStore.open(path)
    truth = truth_of(st)
    assert truth is not None and truth["steps"]
    g = st.root["truth"]
    pos = np.asarray(g["marker_position_m"][...])
    labels = list(g.attrs["labels"])
    ts = np.asarray(st.root["frames"]["timestamp_us"][...])
    t = (ts - ts[0]) / 1e6
    for s in truth["steps"]:
        other = "L" if s["side"] == "R" else "R"
        lead = np.interp(s["end_s"], t, pos[:, labels.index(f"{s['side']}_HEE"), 0])
        trail = np.interp(s["start_s"], t, pos[:, labels.index(f"{other}_HEE"), 0])
        assert s["length_m"] == pytest.approx(lead - trail, abs=1e-9)
        assert s["length_at_hs_m"] is not None and s["length_at_hs_m"] < s["length_m"]  # the trailing heel rose
