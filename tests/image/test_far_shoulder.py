"""subject-model 1.17: the far-side shoulder label is judged at the height the candidate's ray reaches
up to the far shoulder's lateral plane (``far_shoulder_plane_m``, :func:`far_plane_heights`).

The near rule restores a far shoulder seen past the trunk on the trunk's surface in front of it,
0.2-0.3 m too near: the candidate lies on the near side of the midline and, along its ray from a
camera below the shoulder, 3-5 cm low. Version 1.16's joint labeller charged it the
capped lateral term plus that height error, more than leaving it unlabelled."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.common.upper_body_model import far_plane_heights, label_upper_joint_batch
from kinegait.stages.identify.subject_model import LABELS, SubjectModel

L_SHO = LABELS.index("L_SHO")
CAMERA = np.array([0.0, -2.75, 0.9])  # floor coordinates (forward, w, h) of a camera 0.9 m high, 2.75 m away
W_MID = -0.03
MODEL = {"heights_m": {0: 1.374, 1: 0.869, 2: 0.674, 3: 0.473}, "D0": 0.508, "D1": 0.195, "D2": 0.201}


def _on_ray(point: np.ndarray, w: float) -> np.ndarray:
    """The point of the camera ray through ``point`` whose lateral coordinate is ``w``."""
    lam = (w - CAMERA[1]) / (point[1] - CAMERA[1])
    return CAMERA + lam * (point - CAMERA)


def _frame(far_shoulder: bool = True) -> np.ndarray:
    """Upper-body candidates (k, 3) of one frame: the near side's shoulder, hip, femur and knee markers
    at their model heights, and (``far_shoulder``) the far shoulder, truly 0.23 m beyond the midline at
    the model height, restored 0.3 m nearer (on the trunk in front of it)."""
    s = -1.0
    near = [[s, -0.18, 1.374], [s + 0.02, -0.15, 0.869], [s + 0.03, -0.14, 0.674], [s + 0.05, -0.13, 0.473]]
    if not far_shoulder:
        return np.array(near)
    truth = np.array([s, W_MID + 0.23, 1.374])
    restored = _on_ray(truth, truth[1] - 0.30)
    return np.array([*near, restored])


def test_far_plane_heights_reach_the_far_plane_only_behind_the_restored_point() -> None:
    truth = np.array([-1.0, 0.2, 1.38])
    restored = _on_ray(truth, -0.1)
    assert restored[2] == pytest.approx(1.331, abs=1e-3)  # the near rule's point: 4.9 cm low
    fc = np.array([[restored, _on_ray(truth, 0.3)]])
    h = far_plane_heights(fc, CAMERA, 0.2)
    assert h[0, 0] == pytest.approx(1.38)  # moved back along its ray onto the plane
    assert h[0, 1] == pytest.approx(fc[0, 1, 2])  # restored beyond the plane: its own height


def test_a_far_shoulder_restored_on_the_trunk_is_labelled() -> None:
    fc = _frame()[None]
    assert fc[0, 4, 1] < W_MID - 0.06 and fc[0, 4, 2] < 1.374 - 0.035  # the case: near side, 5 cm low
    old = label_upper_joint_batch(fc, MODEL, W_MID, 0.15)  # version 1.16
    assert old[0].tolist() == [0, 1, 2, 3, -1]  # lateral cap 1 + height 0.8 > none 1.5: unlabelled
    h_far = far_plane_heights(fc, CAMERA, W_MID + SubjectModel.Config().far_shoulder_plane_m)
    new = label_upper_joint_batch(fc, MODEL, W_MID, 0.15, h_far=h_far)
    assert new[0].tolist() == [0, 1, 2, 3, 4]  # joint label 4 = L_SHO; the near side's labels unchanged


def test_a_lone_near_shoulder_stays_the_right_shoulder() -> None:
    """The far plane lowers the far labels' height cost only: a near shoulder is no more likely the far one,
    alone or next to a far shoulder candidate."""
    for fc in (_frame(far_shoulder=False)[None], _frame()[None, [0, 4]]):
        h_far = far_plane_heights(fc, CAMERA, W_MID + 0.3)
        assert label_upper_joint_batch(fc, MODEL, W_MID, 0.15, h_far=h_far)[0, 0] == 0  # R_SHO


@pytest.fixture(scope="module")
def entering_walk(simulated_walk) -> dict:
    """A hemiparetic 1.68 m subject at 2.75 m (development cohort seed 17, S02_T01): at the entry the far
    shoulder is in view and detected for 14 frames, restored 0.27-0.32 m too near and 4-5 cm low."""
    return simulated_walk(pattern="hemiparetic", seed=17100, subject="S02", anthropometry={"height_m": 1.6768},
                          affected_side="R", n_strides=3)


def _far_shoulder_frames(tr: dict, **cfg) -> tuple[int, int]:
    """(visible and detected far-shoulder frames, those labelled L_SHO on its candidate)."""
    m = SubjectModel(cfg).run(tr["ctx"], frames=tr["frames"], blobs=tr["blobs"], scene=tr["scene"])["markers"]
    cen = np.asarray(tr["blobs"].centroid_px, np.float64)
    d = np.linalg.norm(cen - tr["px"][:, L_SHO, None], axis=-1)
    seen = tr["vis"][:, L_SHO] & (np.where(np.isnan(d), np.inf, d).min(axis=1) < 2.0)
    right = np.linalg.norm(np.asarray(m.centroid_px, np.float64)[:, L_SHO] - tr["px"][:, L_SHO], axis=-1) < 2.0
    return int(seen.sum()), int((seen & right).sum())


def test_the_far_shoulder_at_the_entry_is_labelled(entering_walk) -> None:
    seen, old = _far_shoulder_frames(entering_walk, far_shoulder_plane_m=0.0)  # version 1.16
    assert seen >= 10
    assert old <= seen // 2  # 1.16: 5 of 14 (the per-frame labeller gave it 4, the vote kept 5)
    _, new = _far_shoulder_frames(entering_walk)
    assert new >= seen - 1  # 1.17: 14 of 14
