"""Subject-model 1.29 (midline_drift): the sagittal midplane follows the path's lateral drift."""

from __future__ import annotations

import numpy as np
from kinegait.stages.common.subject_estimate import body_midline, body_midline_drift
from kinegait.stages.common.upper_body_model import label_upper_joint_batch
from kinegait.stages.identify.subject_model import SubjectModel


def _walk(drift_m: float, t_n: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """Upper-body candidates (T, 4, 3) floor coordinates: near hip and knee at w = -0.10 m, far hip
    and knee at +0.12 m, all moving laterally by ``drift_m`` over the trial."""
    shift = drift_m * np.arange(t_n) / (t_n - 1)
    fc = np.zeros((t_n, 4, 3))
    fc[:, :, 1] = np.array([-0.10, -0.10, 0.12, 0.12])[None, :] + shift[:, None]
    fc[:, :, 2] = np.array([1.0, 0.5, 1.0, 0.5])
    return fc, np.ones((t_n, 4), bool)


def test_midline_follows_the_drift() -> None:
    fc, ok = _walk(0.12)
    w = body_midline_drift(fc, ok, near_group_m=0.12, offset_m=0.10)
    assert w.shape == (100,)
    assert abs(w[0] - 0.0) < 0.005 and abs(w[-1] - 0.12) < 0.005
    # without drift, the trial's one midplane (body_midline)
    fc0, ok0 = _walk(0.0)
    assert np.allclose(body_midline_drift(fc0, ok0, 0.12, 0.10), body_midline(fc0, ok0, 0.12, 0.10))


def test_a_drifted_near_hip_keeps_its_side() -> None:
    # at the end of a walk that drifted 0.2 m away from the camera the near hip lies at w = +0.10, beyond
    # the trial's one midplane (0.07 m here): labelled the far hip there, the near hip on the drifting one
    fc, ok = _walk(0.2)
    model = {"heights_m": {0: 1.4, 1: 1.0, 2: 0.7, 3: 0.5}, "D0": 0.4, "D1": 0.3, "D2": 0.2}
    last = fc[-1:, [0]]  # the near hip alone in the last frame
    w_const = body_midline(fc, ok, 0.12, 0.10)
    w_drift = body_midline_drift(fc, ok, 0.12, 0.10)
    assert 0.06 < w_const < 0.08 and abs(w_drift[-1] - 0.20) < 0.005
    assert label_upper_joint_batch(last, model, w_const, 0.15)[0, 0] == 5  # L_HIP (joint label 5)
    assert label_upper_joint_batch(last, model, w_drift[-1:], 0.15)[0, 0] == 1  # R_HIP
    assert SubjectModel.Config().midline_drift  # version 1.29: on


def test_the_tracking_plugin_keeps_one_midplane() -> None:
    # its seed labelling stays as before subject-model 1.29 (its tracks followed fewer markers with it)
    from kinegait.stages.identify.tracking import Tracking

    assert not Tracking.Config().midline_drift
