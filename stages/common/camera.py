"""Depth-camera geometry: Brown distortion, depth-to-camera-space projection and its inverse.

Follows libfreenect2's ``Registration`` (shared reference kinect_v2.md, section 1.2):

* ``distort``: Brown radial (k1, k2, k3) + tangential (p1, p2) model in normalised coordinates,
  OpenCV ``[k1, k2, p1, p2, k3]`` convention (libfreenect2 ``RegistrationImpl::distort``).
* ``getPointXYZ``: a raw (distorted) depth pixel at column c, row r with depth d (mm) maps to the
  normalised distorted coordinates ``((c + 0.5 - cx)/fx, (r + 0.5 - cy)/fy)``; these are
  undistorted to (xu, yu) and ``(X, Y, Z) = (xu Z, yu Z, Z)`` with ``Z = d / 1000``.

``pixel_offset_px`` is the +0.5 pixel-centre convention of libfreenect2; pass 0.0 for the plain
OpenCV convention (``u = fx x + cx``) used by renderers that put pixel centres at integers.

Camera frame: metres, X right, Y down, Z forward. Pixels: (u, v) = (column, row).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from kinegait.trial import Intrinsics

__all__ = [
    "LIBFREENECT2_PIXEL_OFFSET",
    "border_rays",
    "camera_to_pixel",
    "depth_to_points",
    "distort_normalized",
    "pixel_rays",
    "pixel_to_camera",
    "ray_table",
    "undistort_normalized",
]

#: libfreenect2's getPointXYZ adds half a pixel to the column/row index.
LIBFREENECT2_PIXEL_OFFSET = 0.5


def distort_normalized(x: np.ndarray, y: np.ndarray, k: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Apply Brown distortion to undistorted normalised coordinates (x = X/Z, y = Y/Z)."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    r2 = x * x + y * y
    kr = 1.0 + r2 * (k.k1 + r2 * (k.k2 + r2 * k.k3))
    xd = x * kr + k.p2 * (r2 + 2.0 * x * x) + 2.0 * k.p1 * x * y
    yd = y * kr + k.p1 * (r2 + 2.0 * y * y) + 2.0 * k.p2 * x * y
    return xd, yd


def undistort_normalized(xd: np.ndarray, yd: np.ndarray, k: Intrinsics, iterations: int = 30,
                         tol: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
    """Invert :func:`distort_normalized` by Newton iterations on the 2x2 Jacobian (vectorised).

    Converges to ~1e-12 within a few iterations over the Kinect v2 field of view; raises
    ``RuntimeError`` when it does not (distortion too strong for the coordinates given).
    """
    xd = np.asarray(xd, np.float64)
    yd = np.asarray(yd, np.float64)
    x = xd.copy()
    y = yd.copy()
    for _ in range(iterations):
        fx_, fy_ = distort_normalized(x, y, k)
        ex = fx_ - xd
        ey = fy_ - yd
        err = np.nanmax(np.abs(np.concatenate([np.ravel(ex), np.ravel(ey), [0.0]])))
        if err < tol:
            return x, y
        r2 = x * x + y * y
        kr = 1.0 + r2 * (k.k1 + r2 * (k.k2 + r2 * k.k3))
        dkr = 2.0 * (k.k1 + r2 * (2.0 * k.k2 + 3.0 * k.k3 * r2))  # d kr / d r2 * 2
        j11 = kr + x * x * dkr + 6.0 * k.p2 * x + 2.0 * k.p1 * y
        j12 = x * y * dkr + 2.0 * k.p1 * x + 2.0 * k.p2 * y
        j21 = x * y * dkr + 2.0 * k.p1 * x + 2.0 * k.p2 * y
        j22 = kr + y * y * dkr + 6.0 * k.p1 * y + 2.0 * k.p2 * x
        det = j11 * j22 - j12 * j21
        x = x - (j22 * ex - j12 * ey) / det
        y = y - (-j21 * ex + j11 * ey) / det
    fx_, fy_ = distort_normalized(x, y, k)
    err = np.nanmax(np.abs(np.concatenate([np.ravel(fx_ - xd), np.ravel(fy_ - yd), [0.0]])))
    if err > 1e-9:
        raise RuntimeError(f"undistortion did not converge (residual {err:.2e}); check the intrinsics {k}")
    return x, y


def pixel_rays(u: np.ndarray, v: np.ndarray, k: Intrinsics,
               pixel_offset_px: float = LIBFREENECT2_PIXEL_OFFSET) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted normalised ray (X/Z, Y/Z) of raw image pixels (u = column, v = row, px)."""
    xd = (np.asarray(u, np.float64) + pixel_offset_px - k.cx) / k.fx
    yd = (np.asarray(v, np.float64) + pixel_offset_px - k.cy) / k.fy
    return undistort_normalized(xd, yd, k)


def border_rays(k: Intrinsics, width: int, height: int,
                pixel_offset_px: float = LIBFREENECT2_PIXEL_OFFSET) -> np.ndarray:
    """Undistorted ray directions (2 * height, 3) = (X/Z, Y/Z, 1) through the outer edges of the first
    and last pixel columns, every row: the left and right edges of what the sensor sees."""
    v = np.arange(int(height), dtype=np.float64)
    u = np.concatenate([np.full_like(v, -0.5), np.full_like(v, int(width) - 0.5)])
    xu, yu = pixel_rays(u, np.concatenate([v, v]), k, pixel_offset_px)
    return np.stack([xu, yu, np.ones_like(xu)], axis=-1)


def pixel_to_camera(u: np.ndarray, v: np.ndarray, z_m: np.ndarray, k: Intrinsics,
                    pixel_offset_px: float = LIBFREENECT2_PIXEL_OFFSET) -> np.ndarray:
    """Camera-space points (..., 3) in m of raw pixels (u, v) with depth Z ``z_m`` (m; not radial).

    Like libfreenect2 ``getPointXYZ``; non-positive or NaN depth gives NaN points.
    """
    xu, yu = pixel_rays(u, v, k, pixel_offset_px)
    z = np.asarray(z_m, np.float64)
    z = np.where(z > 0.001, z, np.nan)
    return np.stack(np.broadcast_arrays(xu * z, yu * z, z), axis=-1)


def camera_to_pixel(points_m: np.ndarray, k: Intrinsics,
                    pixel_offset_px: float = LIBFREENECT2_PIXEL_OFFSET) -> np.ndarray:
    """Raw (distorted) pixel coordinates (..., 2) = (u, v) px of camera-space points (..., 3) m.

    The inverse of :func:`pixel_to_camera`; points with Z <= 0 give NaN.
    """
    p = np.asarray(points_m, np.float64)
    z = np.where(p[..., 2] > 0, p[..., 2], np.nan)
    xd, yd = distort_normalized(p[..., 0] / z, p[..., 1] / z, k)
    return np.stack([xd * k.fx + k.cx - pixel_offset_px, yd * k.fy + k.cy - pixel_offset_px], axis=-1)


@lru_cache(maxsize=8)
def _ray_table(k: Intrinsics, width: int, height: int, pixel_offset_px: float) -> np.ndarray:
    vv, uu = np.mgrid[0:height, 0:width]
    xu, yu = pixel_rays(uu, vv, k, pixel_offset_px)
    table = np.stack([xu, yu], axis=-1)
    table.flags.writeable = False
    return table


def ray_table(k: Intrinsics, width: int = 512, height: int = 424,
              pixel_offset_px: float = LIBFREENECT2_PIXEL_OFFSET) -> np.ndarray:
    """Per-pixel (X/Z, Y/Z) multipliers (height, width, 2), like the SDK's DepthFrameToCameraSpaceTable.

    Cached per intrinsics; read-only.
    """
    return _ray_table(k, int(width), int(height), float(pixel_offset_px))


def depth_to_points(depth_mm: np.ndarray, k: Intrinsics, depth_unit_mm: float = 1.0,
                    pixel_offset_px: float = LIBFREENECT2_PIXEL_OFFSET) -> np.ndarray:
    """Camera-space point cloud (..., H, W, 3) m of depth images (..., H, W) in depth units.

    Depth 0 (invalid) gives NaN points. Like the SDK's ``MapDepthFrameToCameraSpace``.
    """
    d = np.asarray(depth_mm)
    h, w = d.shape[-2:]
    table = ray_table(k, w, h, pixel_offset_px)
    z = d.astype(np.float64) * (depth_unit_mm / 1000.0)
    z = np.where(z > 0.001, z, np.nan)
    return np.stack([table[..., 0] * z, table[..., 1] * z, z], axis=-1)
