"""subject-model 1.37: where the far heel marker is missing, a lone far-foot marker is not called the heel.

The far foot's visibility prior (``far_lateral_cost``) calls a lone far-foot marker the heel: its
ankle and toe markers face away from the camera. On the render of a real walk (c3dorg s09) the
capture's left heel marker is missing from 3.2 s on, and at the exit the far ankle and toe, each
seen alone, were called the heel (7 labelling errors)."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.common.foot_model import absent_far_heel_prior

L_ANK, L_HEE, L_TOE = 11, 12, 13


def _lab(pattern: str) -> np.ndarray:
    """Labels per frame from a string: 't' = the far foot's whole triangle, 'w' = far ankle + toe (no
    heel), 'h' = heel with the toe, 'l' = the heel label alone, '.' = no far-foot label."""
    lab = np.full((len(pattern), 14), -1)
    for t, c in enumerate(pattern):
        cols = {"t": (L_ANK, L_HEE, L_TOE), "w": (L_ANK, L_TOE), "h": (L_HEE, L_TOE), "l": (L_HEE,), ".": ()}[c]
        for i, col in enumerate(cols):
            lab[t, col] = i
    return lab


def test_a_run_without_a_whole_triangle_but_with_heelless_whole_feet_turns_the_prior_round() -> None:
    lab = _lab("t" * 20 + "w" * 12 + "l" * 8 + "h" * 4 + "." * 20)
    prior = absent_far_heel_prior(lab, 0.5, 5)
    assert prior is not None and prior.shape == (len(lab), 6)
    flagged = np.flatnonzero(prior[:, 4] > 0)
    # the run after the last whole triangle (frame 19), to the end: its heel labels too
    np.testing.assert_array_equal(flagged, np.arange(20, len(lab)))
    np.testing.assert_array_equal(prior[flagged, 4], 0.5)
    np.testing.assert_array_equal(prior[flagged][:, [3, 5]], -0.5)
    assert not prior[:, :3].any()  # the near foot is not touched
    assert not prior[:20].any()


def test_a_run_between_whole_triangles_is_judged_on_its_own() -> None:
    lab = _lab("t" + "w" * 4 + "l" * 10 + "t" + "w" * 6 + "l" * 3 + "t" + "l" * 20)
    prior = absent_far_heel_prior(lab, 0.5, 5)
    assert prior is not None
    flagged = prior[:, 4] > 0
    assert not flagged[:16].any()  # 4 heel-less whole feet: hidden for a moment, not missing
    assert flagged[16:25].all()  # 6 of them
    assert not flagged[25:].any()


def test_a_trial_without_a_whole_triangle_is_one_run() -> None:
    prior = absent_far_heel_prior(_lab("l" * 3 + "w" * 6 + "l" * 10), 0.5, 5)
    assert prior is not None and (prior[:, 4] > 0).all()  # the lone heels before the evidence too


def test_no_evidence_keeps_the_prior() -> None:
    assert absent_far_heel_prior(_lab("l" * 60), 0.5, 5) is None  # the prior's own lone heels are no evidence
    assert absent_far_heel_prior(_lab("h" * 60), 0.5, 5) is None  # nor a heel beside one other marker
    assert absent_far_heel_prior(_lab("w" * 30 + "l" * 30), 0.5, 0) is None  # 0 = off (version 1.36)
    assert absent_far_heel_prior(np.full((0, 14), -1), 0.5, 5) is None


@pytest.fixture(scope="module")
def walk_losing_far_heel(tmp_path_factory) -> dict:
    """A simulated healthy walk whose far (left) heel marker is gone from 60 % of the motion on (as a
    marker that fell off, or one the capture lost), cleaned and detected, with its truth."""
    import dataclasses

    from kinegait.stages.clean.walkway_roi import WalkwayRoi
    from kinegait.stages.detect.kernel_cluster import KernelCluster
    from kinegait.stages.identify.subject_model import LABELS
    from kinegait.stages.source.simulated import SimulatedConfig, build_motion, sim_params, write_simulation
    from kinegait.stages.source.simulator.engine import prepare

    from kinegait.artifacts import Frames
    from kinegait.stage import StageContext
    from kinegait.store import TrialStore
    from kinegait.trial import TrialInfo

    seed, cfg = 2, SimulatedConfig()
    params = sim_params(cfg)
    gait = build_motion({"seed": seed, "n_strides": 3}, seed, cfg.marker_diameter_m / 2)
    pos, t = gait.motion.positions_m.copy(), gait.motion.time_s
    pos[t >= t[0] + 0.6 * (t[-1] - t[0]), LABELS.index("L_HEE")] = np.nan
    gait = dataclasses.replace(gait, motion=dataclasses.replace(gait.motion, positions_m=pos))
    path = tmp_path_factory.mktemp("heel") / "walk.kgtrial"
    with TrialStore.create(path, TrialInfo(trial_id="walk", subject_id="S01")) as store:
        write_simulation(store, prepare(gait, params, seed), params, seed)
    st = TrialStore.open(path)
    fr = st.read_frames()
    frames = Frames(ir=np.asarray(fr.ir), depth=np.asarray(fr.depth), timestamp_us=fr.timestamp_us)
    ctx = StageContext(trial=st.info, node="t", frames=range(frames.ir.shape[0]))
    scene = WalkwayRoi({}).run(ctx, frames=frames)["scene"]
    g = st.group("truth")
    return {"ctx": ctx, "frames": frames, "scene": scene,
            "blobs": KernelCluster().run(ctx, frames=frames, scene=scene)["blobs"],
            "px": np.asarray(g["marker_px"], np.float64), "vis": np.asarray(g["visibility"])}


def test_a_walk_that_loses_its_far_heel_marker_keeps_its_ankle_and_toe_labels(walk_losing_far_heel) -> None:
    from kinegait.stages.identify.subject_model import LABELS, SubjectModel

    w = walk_losing_far_heel
    heel = LABELS.index("L_HEE")
    gone = w["vis"][:, heel] == 3  # truth: missing in the motion capture
    assert gone.sum() >= 20

    def run(**cfg: int) -> tuple[int, float]:
        m = SubjectModel(cfg).run(w["ctx"], frames=w["frames"], blobs=w["blobs"], scene=w["scene"])["markers"]
        c = np.asarray(m.centroid_px, np.float64)
        heel_where_gone = int((gone & np.isfinite(c[:, heel, 0])).sum())
        seen = w["vis"] == 0
        right = seen & (np.linalg.norm(c - w["px"], axis=2) < 2.0)
        return heel_where_gone, right.sum() / seen.sum()

    heel_now, acc_now = run()
    heel_before, acc_before = run(absent_heel_min_frames=0)  # version 1.36
    assert heel_before >= 15  # the far ankle, then alone, called the heel for the rest of the walk
    assert heel_now == 0
    assert acc_now >= 0.99 and acc_now > acc_before + 0.01
