"""subject-model 1.31 (``border_foot_cost``): a foot cut by the image's side edge shows its front
first when entering and its back last when leaving, so near the entry edge a heel label whose foot
has no toe label pays a cost (and a toe label near the exit edge whose foot has no heel label)."""

from __future__ import annotations

import numpy as np
from kinegait.stages.common.foot_model import border_foot_zones, label_feet_batch
from kinegait.stages.identify.subject_model import SubjectModel

FOOT = ["R_ANK", "R_HEE", "R_TOE", "L_ANK", "L_HEE", "L_TOE"]
# the model the seed-13 development trial S03_T03 estimated (heights of ankle, heel, toe; foot triangle)
MODEL = {"heights_m": {4: 0.067, 5: 0.044, 6: 0.019}, "AH": 0.071, "AT": 0.152, "HT": 0.211, "KA": 0.451,
         "KH": 0.478}
NAN2 = np.full((1, 2), np.nan)


def _labels(fc: list[list[float]], zones: tuple[list[bool], list[bool]] | None, cost: float = 0.25) -> list[str]:
    """Foot labels of one frame's candidates (floor coordinates forward, w, h in m; w_mid -0.08 m)."""
    ez = None if zones is None else (np.array([zones[0]]), np.array([zones[1]]))
    labels, _ = label_feet_batch(np.array([fc], np.float64), MODEL, np.array([-0.08]), NAN2, NAN2,
                                 far_lateral_cost=0.5, toe_behind_cost=1.0, edge_zones=ez, edge_cost=cost)
    return [FOOT[i] for i in labels[0]]


def test_lone_far_toe_at_the_entry_edge_is_the_toe() -> None:
    """That trial's frames 0-11: the far toe alone in view at the left edge (the subject walks to +x),
    its heel and ankle still outside the image. The far foot's visibility prior (its lateral markers
    face away) made it a heel: the posterior heel marker has no lateral term, so either side's."""
    toe = [[-1.852, 0.004, 0.021]]
    assert _labels(toe, None) == ["R_HEE"]  # version 1.30
    assert _labels(toe, ([True], [False])) == ["L_TOE"]
    assert _labels(toe, ([False], [False])) == ["R_HEE"]  # away from the edge the priors decide as before
    assert _labels(toe, ([True], [False]), cost=0.0) == ["R_HEE"]


def test_lone_heel_at_the_exit_edge_stays_the_heel() -> None:
    heel = [[-1.852, 0.004, 0.044]]
    assert _labels(heel, None) == ["R_HEE"]
    assert _labels(heel, ([False], [True])) == ["R_HEE"]  # leaving, the back of the foot is seen last


def test_a_whole_foot_at_the_edge_keeps_its_labels() -> None:
    """Heel, ankle and toe of the near foot in view at the entry edge: no label is charged (the heel
    has its toe), so the triangle decides as before."""
    foot = [[-1.90, -0.12, 0.044], [-1.85, -0.16, 0.067], [-1.70, -0.16, 0.019]]
    before = _labels(foot, None)
    assert before == ["R_HEE", "R_ANK", "R_TOE"]
    assert _labels(foot, ([True, True, True], [False, False, False])) == before


def test_border_foot_zones_follow_the_walking_direction() -> None:
    """One foot length (0.21 m at 2.5 m through fx 365 px: 30.7 px) from the edges of a 512 px image."""
    x = np.array([[5.0, 29.0, 33.0, 256.0, 480.0, 500.0]])
    z = np.full_like(x, 2.5)
    entry, exit_ = border_foot_zones(x, z, 0.21, 365.0, 512, toward_plus_x=True)
    assert entry.tolist() == [[True, True, False, False, False, False]]
    assert exit_.tolist() == [[False, False, False, False, False, True]]
    entry_m, exit_m = border_foot_zones(x, z, 0.21, 365.0, 512, toward_plus_x=False)
    np.testing.assert_array_equal(entry_m, exit_)
    np.testing.assert_array_equal(exit_m, entry)
    # a point far away has a shorter foot in the image; NaN depth or centroid: in no zone
    far, _ = border_foot_zones(np.array([[29.0, np.nan, 5.0]]), np.array([[5.0, 2.5, np.nan]]), 0.21, 365.0, 512, True)
    assert far.tolist() == [[False, False, False]]


def test_switch_restores_version_1_30() -> None:
    assert SubjectModel.Config().border_foot_cost == 0.25
    assert SubjectModel.Config(border_foot_cost=0.0).border_foot_cost == 0.0
