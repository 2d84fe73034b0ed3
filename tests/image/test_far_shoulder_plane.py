"""subject-model 1.27 (``far_shoulder_separation_m``): the far shoulder, restored on the trunk in front
of it in every frame, moves along its ray onto the near shoulder's plane plus the shoulder separation."""

from __future__ import annotations

import dataclasses

import numpy as np
from kinegait.stages.common.side_planes import snap_far_shoulder, snap_to_side_plane
from kinegait.stages.identify.subject_model import LABELS, SubjectModel

# camera looking along +Z at a walkway 2.5 m away: s = X, w = Z - 2.5 (away from the camera), h = 1 - Y
ROI = {"centroid_m": [0.0, 0.0, 2.5], "walk_axis": [1.0, 0.0, 0.0], "lateral_axis": [0.0, 0.0, 1.0],
       "normal": [0.0, -1.0, 0.0], "offset_m": 1.0}
NEAR, FAR = 0, 1


def _shoulders(n: int = 40, sep_m: float = 0.33) -> tuple[np.ndarray, np.ndarray]:
    """Truth and measurement (n, 2, 3): the near shoulder on w = -0.16, the far one ``sep_m`` beyond,
    measured on the trunk's surface 0.25 m nearer along its ray in every frame."""
    x = np.linspace(-1.0, 1.0, n)
    truth = np.zeros((n, 2, 3))
    truth[:, NEAR] = np.stack([x, np.full(n, -0.4), np.full(n, 2.34)], -1)
    truth[:, FAR] = np.stack([x + 0.02, np.full(n, -0.4), np.full(n, 2.34 + sep_m)], -1)
    meas = truth.copy()
    norm = np.linalg.norm(meas[:, FAR], axis=-1, keepdims=True)
    meas[:, FAR] *= (norm - 0.25) / norm
    return truth, meas


def test_far_shoulder_goes_onto_the_near_shoulder_plane_plus_the_separation() -> None:
    truth, meas = _shoulders(sep_m=0.33)
    before = meas.copy()
    # its own median plane is the trunk's: the far-leg constraint cannot move it
    _same, none = snap_to_side_plane(meas, ROI, [FAR], max_dev_m=0.05)
    assert not none.any()
    out, moved = snap_far_shoulder(meas, ROI, FAR, NEAR, 0.33, max_dev_m=0.05)
    np.testing.assert_array_equal(meas, before)  # the input is not modified
    assert moved[:, FAR].all() and not moved[:, NEAR].any()
    assert np.linalg.norm(out[:, FAR] - truth[:, FAR], axis=-1).max() < 1e-9
    ray_in = meas[:, FAR] / np.linalg.norm(meas[:, FAR], axis=-1, keepdims=True)
    ray_out = out[:, FAR] / np.linalg.norm(out[:, FAR], axis=-1, keepdims=True)
    np.testing.assert_allclose(ray_in, ray_out, atol=1e-12)  # the centroid's ray is kept
    # a wrong separation leaves an error of about its own size, not the trunk's 0.25 m
    off, _ = snap_far_shoulder(meas, ROI, FAR, NEAR, 0.28, max_dev_m=0.05)
    err = np.linalg.norm(off[:, FAR] - truth[:, FAR], axis=-1)
    assert 0.04 < err.min() and err.max() < 0.07


def test_points_near_or_beyond_the_plane_stay() -> None:
    truth, _ = _shoulders(sep_m=0.33)
    out, moved = snap_far_shoulder(truth, ROI, FAR, NEAR, 0.36, max_dev_m=0.05)  # 3 cm off: within the tolerance
    assert not moved.any()
    out, moved = snap_far_shoulder(truth, ROI, FAR, NEAR, 0.20, max_dev_m=0.05)  # the plane nearer: one-sided
    assert not moved.any()
    np.testing.assert_array_equal(out, truth)
    _off, moved = snap_far_shoulder(truth, ROI, FAR, NEAR, 0.0, max_dev_m=0.05)
    assert not moved.any()


def test_switch_restores_version_1_26() -> None:
    assert SubjectModel.Config().far_shoulder_separation_m == 0.32
    assert SubjectModel.Config(far_shoulder_separation_m=0.0).far_shoulder_separation_m == 0.0


def test_identify_places_the_far_shoulder_near_its_truth(simulated_walk) -> None:
    """The 1.17 test walk (seed 17, S02_T01, 1.68 m at 2.75 m): its far shoulder, seen at the entry,
    was restored 0.27-0.32 m too near (1.26; median 0.31 m); on the default plane its median error is 0.07 m."""
    tr = simulated_walk(pattern="hemiparetic", seed=17100, subject="S02", anthropometry={"height_m": 1.6768},
                        affected_side="R", n_strides=3)
    j = LABELS.index("L_SHO")

    def errors_in(ctx, **cfg: float) -> np.ndarray:
        m = SubjectModel(cfg).run(ctx, frames=tr["frames"], blobs=tr["blobs"], scene=tr["scene"])["markers"]
        right = np.linalg.norm(np.asarray(m.centroid_px, np.float64)[:, j] - tr["px"][:, j], axis=-1) < 2.0
        return np.linalg.norm(np.asarray(m.position_m, np.float64)[right, j] - tr["pos"][right, j], axis=-1)

    def errors(**cfg: float) -> np.ndarray:
        return errors_in(tr["ctx"], **cfg)

    old, new = errors(far_shoulder_separation_m=0.0), errors()
    assert old.size >= 10 and old.size == new.size
    assert np.median(old) > 0.2
    assert np.median(new) < 0.1 and (new < old).all()
    # a trial's measured separation overrides the default; the switch at 0 is version 1.26 for it too
    measured = dataclasses.replace(tr["ctx"], trial=tr["ctx"].trial.model_copy(
        update={"subject_model": {**tr["ctx"].trial.subject_model, "shoulder_separation_m": 0.45}}))
    wide = errors_in(measured)
    assert wide.size == new.size and not np.allclose(wide, new)
    np.testing.assert_array_equal(errors_in(measured, far_shoulder_separation_m=0.0), old)
