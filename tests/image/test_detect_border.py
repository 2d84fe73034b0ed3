"""kernel-cluster 1.3: markers cut by the image border are centred by a circle fit to their free arc."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from kinegait.stages.common.blobs import border_circle_centre
from kinegait.stages.common.synthetic_markers import _stamp
from kinegait.stages.detect.kernel_cluster import KernelCluster, detect_chunk

from kinegait.artifacts import Frames
from kinegait.stage import StageContext
from kinegait.trial import KINECT_V2_DEFAULT_INTRINSICS, TrialInfo

H, W = 60, 80
DEPTH_MM = 1000.0  # a 25 mm marker is 4.6 px in radius at 1 m


def _frame(centres_uv: list[tuple[float, float]], r_px: float) -> tuple[np.ndarray, np.ndarray]:
    """One IR (uint16) + depth (uint16 mm) frame: flat surface at DEPTH_MM with saturated marker discs."""
    ir = np.full((H, W), 2000.0)
    dep = np.full((H, W), DEPTH_MM)
    for cu, cv in centres_uv:
        _stamp(ir, dep, cu, cv, r_px)
    return ir.astype(np.uint16)[None], dep.astype(np.uint16)[None]


def _detect(ir: np.ndarray, dep: np.ndarray, **cfg) -> np.ndarray:
    out, _ = detect_chunk(ir, dep, KernelCluster.Config(**cfg), KINECT_V2_DEFAULT_INTRINSICS, None, (0, 0, W, H))
    return np.array([b[:2] for b in out[0]]).reshape(-1, 2)


@pytest.mark.parametrize("truth", [(0.4, 30.3), (W - 1.3, 20.6), (40.2, 0.3), (-0.8, 40.5)])
def test_clipped_marker_centre_within_half_pixel(truth: tuple[float, float]) -> None:
    ir, dep = _frame([truth], 4.6)
    new = _detect(ir, dep)
    old = _detect(ir, dep, border_centre="centroid")
    assert len(new) == 1 and len(old) == 1
    err_new = np.hypot(*(new[0] - truth))
    err_old = np.hypot(*(old[0] - truth))
    assert err_new < 0.6, (err_new, err_old)
    assert err_old > 1.0  # the visible part's centroid lies about a third of a radius inwards


def test_unclipped_marker_unchanged() -> None:
    ir, dep = _frame([(40.3, 30.7)], 4.6)
    np.testing.assert_array_equal(_detect(ir, dep), _detect(ir, dep, border_centre="centroid"))


def test_border_fit_rejects_blobs_off_the_border_and_short_arcs() -> None:
    b = np.zeros((H, W), np.uint8)
    cv2.circle(b, (40, 30), 4, 1, -1)
    c = cv2.findContours(b, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0][0]
    assert border_circle_centre(c, cv2.boundingRect(c), (H, W)) is None  # not on the border
    b[:] = 0
    b[10:14, 0:2] = 1  # a 2 x 4 sliver at the border: too few free points for a circle
    c = cv2.findContours(b, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0][0]
    assert border_circle_centre(c, cv2.boundingRect(c), (H, W)) is None


def test_stage_output_through_run() -> None:
    ir, dep = _frame([(0.4, 30.3)], 4.6)
    info = TrialInfo(trial_id="border", intrinsics=KINECT_V2_DEFAULT_INTRINSICS)
    frames = Frames(ir=ir, depth=dep, timestamp_us=np.zeros(1, np.int64))
    blobs = KernelCluster().run(StageContext(trial=info, node="d", frames=range(1)), frames=frames)["blobs"]
    cen = blobs.centroid_px[0][np.isfinite(blobs.centroid_px[0, :, 0])]
    assert len(cen) == 1 and np.hypot(*(cen[0] - (0.4, 30.3))) < 0.6
    assert KernelCluster.version == "1.5"
