"""subject-model 1.4: depth restoration leaves the floor's pixels out (floor_margin_m)."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.common.camera import pixel_rays
from kinegait.stages.common.depth_restore import floor_slope, gather_windows, histogram_depths
from kinegait.stages.identify.subject_model import LABELS, SubjectModel

from kinegait.trial import KINECT_V2_DEFAULT_INTRINSICS


def test_the_floor_in_front_of_a_foot_marker_is_not_its_surface() -> None:
    """A camera 0.9 m above the floor looking level; a shoe 40 mm high at Z = 2.5 m; a toe marker
    on it 20 mm above the floor. Below the marker in the image the floor is nearer than the shoe."""
    k = KINECT_V2_DEFAULT_INTRINSICS
    h, w = 424, 512
    vv, uu = np.mgrid[0:h, 0:w]
    xu, yu = pixel_rays(uu, vv, k, 0.5)
    cam_h = 0.9  # camera frame Y down: the floor is Y = 0.9, normal up (0, -1, 0), n.p + d = 0 with d = 0.9
    with np.errstate(divide="ignore"):
        z_floor = np.where(yu > 1e-3, cam_h / yu, np.inf)
    depth = np.where(z_floor < 4.5, z_floor, 0.0)
    shoe = (yu * 2.5 >= cam_h - 0.04) & (yu * 2.5 < cam_h) & (np.abs(xu * 2.5) < 0.15)
    depth = np.where(shoe & (z_floor > 2.5), 2.5, depth)
    marker_uv = np.array([[w / 2 - 0.5, float(np.flatnonzero(shoe[:, w // 2]).mean())]])
    depth_mm = np.rint(depth * 1000).astype(np.uint16)[None]
    cu, cv = np.rint(marker_uv[0]).astype(int)
    depth_mm[0, cv - 2:cv + 3, cu - 2:cu + 3] = 0  # the marker's own pixels have no depth
    slope = floor_slope(np.array([0.0, -1.0, 0.0]), xu, yu)
    half = np.array([6])
    got = {}
    for name, floor in (("raw", None), ("no floor", (slope, cam_h, 0.01, 0))):
        vals, rel, _ = gather_windows(depth_mm, np.zeros(1, np.int64), marker_uv, half, floor=floor)
        got[name] = histogram_depths(vals, rel, near_quantile=0.1)[0][0]
    assert got["raw"] < 2470  # 30+ mm too near: the floor pixels below the marker, nearer than the shoe
    assert got["no floor"] == pytest.approx(2500, abs=5)
    # a window of nothing but floor (a marker lying on it, away from the shoe) keeps the floor when
    # fewer than min_keep pixels would remain, else it has no depth at all
    on_floor = np.array([[w / 2 + 120.0, float(marker_uv[0, 1]) + 40.0]])
    for min_keep, finite in ((0, False), (50, True)):
        vals, rel, _ = gather_windows(depth_mm, np.zeros(1, np.int64), on_floor, half, floor=(slope, cam_h, 0.01, min_keep))
        assert np.isfinite(histogram_depths(vals, rel, near_quantile=0.1)[0][0]) == finite


@pytest.fixture(scope="module")
def walk(simulated_walk) -> dict:
    """A simulated healthy walk at 2.7 m, cleaned and detected."""
    return simulated_walk(pattern="healthy", seed=5, n_strides=2, camera={"distance_m": 2.7})


def test_toe_depth_on_a_simulated_walk(walk) -> None:
    """Toe markers (~2 cm above the floor) were restored 30-60 mm too near with the floor's pixels."""
    err = {}
    for margin in (0.0, SubjectModel.Config().floor_margin_m):
        m = SubjectModel({"floor_margin_m": margin}).run(walk["ctx"], frames=walk["frames"], blobs=walk["blobs"],
                                                          scene=walk["scene"])["markers"]
        errs = []
        for lab in ("R_TOE", "L_TOE"):
            j = LABELS.index(lab)
            ok = np.linalg.norm(np.asarray(m.centroid_px)[:, j] - walk["px"][:, j], axis=-1) < 2.0
            errs.append(1000 * (np.asarray(m.position_m)[ok, j, 2] - walk["pos"][ok, j, 2]))
        err[margin] = float(np.median(np.concatenate(errs)))
    assert err[0.0] < -20  # version 1.3: the floor in front of the shoe
    assert abs(err[SubjectModel.Config().floor_margin_m]) < 10
