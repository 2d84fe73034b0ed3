"""subject-model 1.34 (``foot_plane_boundary``): the second foot labelling charges the near foot's
lateral labels only beyond the midpoint of the first labelling's near and far lateral foot planes,
because real feet sit farther inside the knee than a fixed 0.05 m boundary allows."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from kinegait.stages.common.foot_model import label_feet_batch, near_foot_boundary_offset
from kinegait.stages.identify.subject_model import SubjectModel

from kinegait.cohort import TrialInput
from kinegait.runner import RunOptions, run_pipeline
from kinegait.spec import pipeline_from_dict
from kinegait.store import TrialStore

FOOT = ["R_ANK", "R_HEE", "R_TOE", "L_ANK", "L_HEE", "L_TOE"]
# the model the s09 render (simulator 8) estimated: its ankle markers sit as low as its toe markers
MODEL = {"heights_m": {4: 0.063, 5: 0.0756, 6: 0.056}, "AH": 0.065, "AT": 0.12, "HT": 0.186, "KA": 0.524,
         "KH": 0.55}
KNEE_W = -0.119  # the near knee's lateral floor coordinate in that frame, m
KNEES = np.array([[-1.463, 0.523]]), np.array([[-1.697, 0.506]])  # (forward, h) of the near and far knee, m


def _labels(fc: list[list[float]], w_near: float | None) -> list[str]:
    """Foot labels of one frame as the production labelling scores it (the defaults' priors)."""
    cfg = SubjectModel.Config()
    labels, _ = label_feet_batch(np.array([fc], np.float64), MODEL, np.array([KNEE_W + cfg.foot_midline_offset_m]),
                                 *KNEES, far_lateral_cost=cfg.far_lateral_cost, toe_behind_cost=cfg.toe_behind_cost,
                                 heel_knee_cost=cfg.heel_knee_cost, w_near=None if w_near is None else np.array([w_near]))
    return [FOOT[i] for i in labels[0]]


def test_near_foot_beyond_the_fixed_boundary_is_the_near_foot() -> None:
    """The s09 render's frame 8: the near foot's ankle (its heel merged behind it) and toe lie 9.5 cm
    beyond the near knee. With the fixed boundary (knee + 0.05 m) they were split over the feet (the
    toe the far foot's: its lateral term is free there, and the heel label has none); with the
    trial's boundary from its foot planes (knee + 0.095 m) they are the near foot's ankle and toe."""
    foot = [[-1.549, -0.024, 0.050], [-1.659, -0.023, 0.051]]  # toe, ankle (forward, w, h) m
    assert _labels(foot, None) == ["L_TOE", "R_HEE"]  # version 1.33
    assert _labels(foot, KNEE_W + 0.095) == ["R_TOE", "R_ANK"]


def test_far_foot_keeps_its_boundary() -> None:
    """A far foot restored beyond the near foot's new boundary keeps its labels, and the far foot's
    lateral labels are still charged nearer than knee + 0.05 m (its boundary is not moved)."""
    far = [[-1.75, KNEE_W + 0.16, 0.03], [-1.70, KNEE_W + 0.14, 0.063], [-1.58, KNEE_W + 0.15, 0.056]]
    assert _labels(far, None) == ["L_HEE", "L_ANK", "L_TOE"]
    assert _labels(far, KNEE_W + 0.095) == ["L_HEE", "L_ANK", "L_TOE"]


def _cost_as(label: str, w_m: float, w_near: float | None) -> float:
    """Cost of giving a lone lateral marker at lateral position ``w_m`` the foot label ``label``."""
    prior = np.full((1, 1, 6), 50.0)
    prior[0, 0, FOOT.index(label)] = 0.0
    nan2 = np.full((1, 2), np.nan)
    _, cost = label_feet_batch(np.array([[[-1.70, w_m, 0.063]]]), MODEL, np.array([KNEE_W + 0.05]), nan2, nan2,
                               far_lateral_cost=0.0, prior=prior, w_near=None if w_near is None else np.array([w_near]))
    return float(cost[0])


def test_the_lateral_term_of_each_side() -> None:
    """Near-foot lateral labels are charged beyond ``w_near`` ((w - w_near) / 0.04 m), far-foot ones
    nearer than ``w_mid`` as before: in between, neither side's lateral label is charged."""
    boundary = KNEE_W + 0.095
    assert _cost_as("R_ANK", KNEE_W + 0.09, None) - _cost_as("R_ANK", KNEE_W + 0.09, boundary) == pytest.approx(1.0)
    assert _cost_as("R_ANK", KNEE_W + 0.12, None) - _cost_as("R_ANK", KNEE_W + 0.12, boundary) == pytest.approx(1.125)
    for w in (0.03, 0.07, 0.12):  # the far foot's boundary is not moved
        assert _cost_as("L_ANK", KNEE_W + w, boundary) == pytest.approx(_cost_as("L_ANK", KNEE_W + w, None))
    assert _cost_as("L_ANK", KNEE_W + 0.03, boundary) - _cost_as("L_ANK", KNEE_W + 0.07, boundary) == pytest.approx(0.5)


def _planes_trial(near_off: float, far_off: float, n: int = 30, knee_frames: int | None = None):
    """Floor coordinates with the near knee at w = 0.2 + small sway, and (T, 6) planes."""
    t = np.arange(n)
    knee_w = 0.2 + 0.01 * np.sin(t / 3.0)
    fwd = np.zeros((n, 2, 3))
    fwd[:, 0, 1] = knee_w
    lab = np.full((n, 14), -1)
    lab[: (n if knee_frames is None else knee_frames), 3] = 0  # R_KNE on candidate 0
    planes = np.full((n, 6), np.nan)
    planes[:, [0, 2]] = (knee_w + near_off)[:, None]  # R_ANK, R_TOE
    planes[:, 1] = knee_w + near_off + 0.05  # the heel plane does not count
    planes[:, [3, 5]] = (knee_w + far_off)[:, None]
    return planes, fwd, lab


def test_offset_is_the_midpoint_of_the_lateral_planes() -> None:
    planes, fwd, lab = _planes_trial(0.07, 0.15)
    assert near_foot_boundary_offset(planes, fwd, lab, 0.05, 0.12) == pytest.approx(0.11)
    # one plane per side is enough; the trial-median form (6,) too
    planes[:, 2] = np.nan
    planes[:, 3] = np.nan
    assert near_foot_boundary_offset(planes, fwd, lab, 0.05, 0.12) == pytest.approx(0.11)
    still = _planes_trial(0.07, 0.15)[1]
    still[:, 0, 1] = 0.2
    assert near_foot_boundary_offset(planes[0], still, lab, 0.05, 0.12) == pytest.approx(0.11)


def test_offset_is_clipped_and_needs_both_feet_and_the_knee() -> None:
    assert near_foot_boundary_offset(*_planes_trial(0.02, 0.06), 0.05, 0.12) == pytest.approx(0.05)
    assert near_foot_boundary_offset(*_planes_trial(0.10, 0.30), 0.05, 0.12) == pytest.approx(0.12)
    planes, fwd, lab = _planes_trial(0.07, 0.15)
    planes[:, 3:] = np.nan  # no far foot found in the first labelling
    assert near_foot_boundary_offset(planes, fwd, lab, 0.05, 0.12) is None
    assert near_foot_boundary_offset(*_planes_trial(0.07, 0.15, knee_frames=9), 0.05, 0.12) is None


def test_switch_restores_version_1_33() -> None:
    assert SubjectModel.Config().foot_plane_boundary is True
    assert SubjectModel.Config(foot_plane_boundary=False).foot_plane_boundary is False


def test_a_cap_below_the_far_foots_boundary_does_not_invert_them() -> None:
    """A cap below the far foot's boundary offset (an ablation of foot_midline_offset_m past the
    default cap) keeps the near foot's boundary at the far foot's, not inside it."""
    planes, fwd, lab = _planes_trial(0.07, 0.15)
    assert near_foot_boundary_offset(planes, fwd, lab, 0.05, 0.0) == pytest.approx(0.05)
    assert near_foot_boundary_offset(planes, fwd, lab, 0.15, 0.12) == pytest.approx(0.15)
    assert SubjectModel.Config(foot_midline_offset_m=0.15).foot_plane_boundary_max_m == 0.12  # accepted


@pytest.mark.slow
@pytest.mark.shared
def test_s09_render_entering_foot_is_the_near_foot(tmp_path: Path, realgait_dir: Path) -> None:
    """The render of the real walk c3dorg s09 (simulator 8, seed 3), frames 0-20: the near foot enters
    with its ankle (the heel merged behind it) and toe 9.5-10.7 cm beyond the near knee. Version 1.33
    labelled them the far foot's per frame and the vote then called the ankle "heel" over its stance
    (15 of these marker-frames wrong); with the trial's own boundary they are right."""
    trial = tmp_path / "s09.sim.yaml"
    trial.write_text(yaml.safe_dump({"motion": str(realgait_dir / "c3dorg" / "s09_PlugInC3D.npz"), "seed": 3}))
    wrong = {}
    for on in (True, False):
        spec = {"kinegait": 1, "name": "s09-entry", "stages": {
            "source": {"use": "simulated"}, "clean": {"use": "walkway-roi"}, "detect": {"use": "kernel-cluster"},
            "identify": {"use": "subject-model", "with": {"foot_plane_boundary": on}}}}
        res = run_pipeline(pipeline_from_dict(spec), [TrialInput(str(trial))], RunOptions(out_dir=tmp_path / "out"))
        assert not res.failures, res.failures
        st = TrialStore.open(next((tmp_path / "out").rglob("*.zarr")))
        markers = st.read_product("identify", "markers")
        g = st.group("truth")
        cols = [markers.labels.index(n) for n in ("R_ANK", "R_HEE", "R_TOE")]
        vis = (np.asarray(g["visibility"]) == 0)[:21, cols]
        err = np.linalg.norm(np.asarray(markers.centroid_px)[:21, cols] - np.asarray(g["marker_px"])[:21, cols], axis=-1)
        wrong[on] = int((vis & ~(np.nan_to_num(err, nan=np.inf) < 2.0)).sum())
    assert wrong[True] <= 1
    assert wrong[False] >= 10  # version 1.33
