"""Round trips of the libfreenect2-style projection (kinegait.stages.common.camera)."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.common.camera import (
    camera_to_pixel,
    depth_to_points,
    distort_normalized,
    pixel_to_camera,
    ray_table,
    undistort_normalized,
)

from kinegait.trial import KINECT_V2_DEFAULT_INTRINSICS, Intrinsics

K = KINECT_V2_DEFAULT_INTRINSICS
K_TAN = Intrinsics(fx=366.9, fy=364.8, cx=243.0, cy=207.7, k1=0.0966, k2=-0.283, p1=0.00016, p2=-0.0005, k3=0.105)


@pytest.mark.parametrize("k", [K, K_TAN])
def test_undistort_inverts_distort_over_the_image(k: Intrinsics) -> None:
    vv, uu = np.mgrid[0:424:7, 0:512:7]
    xd = (uu + 0.5 - k.cx) / k.fx
    yd = (vv + 0.5 - k.cy) / k.fy
    x, y = undistort_normalized(xd, yd, k)
    rx, ry = distort_normalized(x, y, k)
    assert np.max(np.abs(rx - xd)) < 1e-10 and np.max(np.abs(ry - yd)) < 1e-10
    # the distortion is not the identity (the test would pass trivially otherwise)
    assert np.max(np.abs(x - xd)) > 1e-3


@pytest.mark.parametrize("offset", [0.5, 0.0])
def test_pixel_camera_round_trip(offset: float) -> None:
    rng = np.random.default_rng(1)
    u = rng.uniform(0, 511, 500)
    v = rng.uniform(0, 423, 500)
    z = rng.uniform(0.5, 4.5, 500)
    p = pixel_to_camera(u, v, z, K, offset)
    assert np.allclose(p[:, 2], z)
    uv = camera_to_pixel(p, K, offset)
    assert np.max(np.abs(uv[:, 0] - u)) < 1e-6 and np.max(np.abs(uv[:, 1] - v)) < 1e-6


def test_principal_point_maps_to_optical_axis() -> None:
    # libfreenect2's +0.5 convention: pixel (cx - 0.5, cy - 0.5) lies on the optical axis
    p = pixel_to_camera(np.array(K.cx - 0.5), np.array(K.cy - 0.5), np.array(2.0), K)
    assert np.allclose(p, [0.0, 0.0, 2.0], atol=1e-12)
    p0 = pixel_to_camera(np.array(K.cx), np.array(K.cy), np.array(2.0), K, 0.0)
    assert np.allclose(p0, [0.0, 0.0, 2.0], atol=1e-12)


def test_depth_to_points_matches_pixelwise_and_marks_invalid() -> None:
    depth = np.full((424, 512), 2500, np.uint16)
    depth[100:110, 200:210] = 0
    pts = depth_to_points(depth, K)
    assert pts.shape == (424, 512, 3)
    assert np.isnan(pts[105, 205]).all()
    ref = pixel_to_camera(np.array(300.0), np.array(50.0), np.array(2.5), K)
    assert np.allclose(pts[50, 300], ref)
    # barrel/pincushion: the corner ray differs from the pinhole ray
    t = ray_table(K)
    assert not t.flags.writeable
    assert abs(t[0, 0, 0] - (0.5 - K.cx) / K.fx) > 1e-3


def test_bad_intrinsics_raise() -> None:
    bad = Intrinsics(fx=365.0, fy=365.0, cx=256.0, cy=212.0, k1=-5.0, k2=0.0, k3=0.0)
    with pytest.raises(RuntimeError, match="did not converge"):
        undistort_normalized(np.array([0.9]), np.array([0.9]), bad, iterations=5)
