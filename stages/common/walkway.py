"""The trapezoidal cylindrical walkway model (paper, Section II-A) and point-in-ROI tests.

Floor coordinates (all metres, derived from the camera frame X right, Y down, Z forward):

* ``n``: unit floor normal pointing up; height above floor ``h = n . p + d``;
* ``a``: walking axis, the camera X axis projected onto the floor (``s = a . (p - c)``);
* ``b``: lateral axis ``n x a`` oriented away from the camera (``w = b . (p - c)``), so w grows
  with distance from the sensor;
* ``c``: centroid of the floor square; ``L = |c|`` is the sensor-to-centroid distance.

The region of interest is a vertical prism ("cylinder") over a trapezoid in the (s, w) floor
plane: ``w`` within the floor square's lateral extent (plus a margin), ``s`` within the view
wedge around the sensor's foot point (it widens with w: a trapezoid; half-angle
``wedge_half_angle_deg``: the sensor's own view edges, :func:`view_wedge_half_angle_deg`, or
beta / 2 as in version 1.0 of the clean stage and in scene models without the key), and also
within the walking start/end points ``s = -/+ L tan(beta / 2)``; heights between ``h_min`` and
``h_max``; and the sensor's reliable depth range ``z_min <= Z <= z_max``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = [
    "fit_plane",
    "ransac_plane",
    "roi_contains",
    "scene_params",
    "to_floor_coords",
    "view_wedge_half_angle_deg",
]


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane (unit normal n pointing up = camera -Y side, offset d; n.p + d = 0)."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if len(p) < 3:
        raise ValueError(f"need at least 3 points to fit a plane, got {len(p)}")
    c = p.mean(axis=0)
    _, s, vt = np.linalg.svd(p - c)
    if s[1] < 1e-9:
        raise ValueError("floor points are collinear; cannot fit a plane")
    n = vt[2]
    if n[1] > 0:  # camera Y points down; the floor normal must point up
        n = -n
    return n, float(-n @ c)


def ransac_plane(points: np.ndarray, threshold_m: float = 0.02, iterations: int = 200,
                 max_tilt_deg: float = 35.0, seed: int = 0) -> tuple[np.ndarray, float, np.ndarray]:
    """RANSAC floor plane among ``points`` (N, 3): normal within ``max_tilt_deg`` of camera up.

    Returns (n, d, inlier mask), refined by least squares on the inliers. Raises ``ValueError``
    when no plane of that orientation is supported by at least 10 % of the points.

    The ``iterations`` minimal samples are drawn one by one as before (same random stream), but
    their inliers are counted together in blocks (one matrix product instead of a pass over the
    points per hypothesis); the first hypothesis with the most inliers wins, as in the loop.
    """
    p = np.asarray(points, np.float64)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) < 50:
        raise ValueError(f"floor RANSAC: only {len(p)} valid depth points")
    rng = np.random.default_rng(seed)
    samples = np.stack([p[rng.choice(len(p), 3, replace=False)] for _ in range(iterations)]) if iterations \
        else np.zeros((0, 3, 3))
    up = np.array([0.0, -1.0, 0.0])
    cos_tilt = np.cos(np.radians(max_tilt_deg))
    normals = np.cross(samples[:, 1] - samples[:, 0], samples[:, 2] - samples[:, 0])
    norms = np.linalg.norm(normals, axis=1)
    ok = norms >= 1e-9
    normals[ok] /= norms[ok, None]
    normals[normals @ up < 0] *= -1.0
    ok &= normals @ up >= cos_tilt
    cand = np.flatnonzero(ok)
    n_c, off_c = normals[cand], np.einsum("ij,ij->i", normals[cand], samples[cand, 0])
    best_count, best_k = 0, -1
    block = max(1, int(4e6 // max(len(p), 1)))  # bounded memory: points x hypotheses booleans
    for b0 in range(0, len(cand), block):
        counts = (np.abs(p @ n_c[b0:b0 + block].T - off_c[b0:b0 + block]) < threshold_m).sum(axis=0)
        k = int(np.argmax(counts)) if counts.size else 0
        if counts.size and counts[k] > best_count:
            best_count, best_k = int(counts[k]), b0 + k
    if best_count < 0.1 * len(p):
        raise ValueError(f"floor RANSAC: no near-horizontal plane found ({best_count} of {len(p)} points)")
    best = np.abs(p @ n_c[best_k] - off_c[best_k]) < threshold_m
    n, d = fit_plane(p[best])
    inl = np.abs(p @ n + d) < threshold_m
    return n, d, inl


def scene_params(corners_m: np.ndarray, *, beta_deg: float, lateral_margin_m: float, height_min_m: float,
                 height_max_m: float, z_min_m: float, z_max_m: float,
                 wedge_half_angle_deg: float | None = None) -> dict[str, Any]:
    """Parameters of the trapezoidal cylinder from the floor square's corners (4, 3) in m.

    ``wedge_half_angle_deg``: the half-angle of the trapezoid's sides; None = beta / 2.
    """
    c4 = np.asarray(corners_m, np.float64)
    if c4.shape != (4, 3) or not np.isfinite(c4).all():
        raise ValueError(f"floor corners: expected 4 finite (x, y, z) points in m, got {c4.tolist()}")
    n, d = fit_plane(c4)
    c = c4.mean(axis=0)
    ex = np.array([1.0, 0.0, 0.0])
    a = ex - (ex @ n) * n
    if np.linalg.norm(a) < 1e-6:
        raise ValueError("floor plane is perpendicular to the camera X axis; cannot define the walking axis")
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    if b @ c < 0:
        b = -b
    w_c = (c4 - c) @ b
    half = float(np.linalg.norm(c) * np.tan(np.radians(beta_deg) / 2))
    cam_s, cam_w = float(a @ -c), float(b @ -c)
    return {
        "model": "trapezoidal-cylinder",
        "centroid_m": c.tolist(), "L_m": float(np.linalg.norm(c)),
        "normal": n.tolist(), "offset_m": d, "walk_axis": a.tolist(), "lateral_axis": b.tolist(),
        "beta_deg": float(beta_deg),
        "wedge_half_angle_deg": float(beta_deg / 2 if wedge_half_angle_deg is None else wedge_half_angle_deg),
        "s_min_m": -half, "s_max_m": half,
        "start_point_m": (c - half * a).tolist(), "end_point_m": (c + half * a).tolist(),
        "w_min_m": float(w_c.min() - lateral_margin_m), "w_max_m": float(w_c.max() + lateral_margin_m),
        "camera_s_m": cam_s, "camera_w_m": cam_w,
        "h_min_m": float(height_min_m), "h_max_m": float(height_max_m),
        "z_min_m": float(z_min_m), "z_max_m": float(z_max_m),
    }


def view_wedge_half_angle_deg(params: dict[str, Any], rays: np.ndarray) -> float:
    """Half-angle (deg) of the floor-plane wedge about the sensor's foot point that holds the given
    camera rays (N, 3) (e.g. :func:`~kinegait.stages.common.camera.border_rays`, the image's left
    and right edges): max over rays of atan(|a . r| / (b . r)).

    Exact for the wedge test of :func:`roi_contains`: a point ``P = Z r`` has ``s - camera_s = Z a . r``
    and ``w - camera_w = Z b . r``. Rays that do not point away from the sensor across the floor
    (``b . r <= 0``) are left out; the result is capped at 89 deg.
    """
    r = np.asarray(rays, np.float64).reshape(-1, 3)
    along = np.abs(r @ np.asarray(params["walk_axis"]))
    across = r @ np.asarray(params["lateral_axis"])
    ok = across > 1e-9
    if not ok.any():
        raise ValueError("no ray points across the walkway; check the floor square and the intrinsics")
    return float(min(np.degrees(np.arctan(np.max(along[ok] / across[ok]))), 89.0))


def to_floor_coords(params: dict[str, Any], points_m: np.ndarray) -> np.ndarray:
    """(s, w, h) floor coordinates (..., 3) of camera-space points (..., 3), m."""
    p = np.asarray(points_m, np.float64)
    c = np.asarray(params["centroid_m"])
    q = p - c
    return np.stack([q @ np.asarray(params["walk_axis"]), q @ np.asarray(params["lateral_axis"]),
                     p @ np.asarray(params["normal"]) + params["offset_m"]], axis=-1)


def roi_contains(params: dict[str, Any], points_m: np.ndarray) -> np.ndarray:
    """True where camera-space points (..., 3) lie inside the walkway ROI (NaN points: False)."""
    p = np.asarray(points_m, np.float64)
    f = to_floor_coords(params, p)
    s, w, h = f[..., 0], f[..., 1], f[..., 2]
    tan = np.tan(np.radians(params.get("wedge_half_angle_deg", params["beta_deg"] / 2)))
    with np.errstate(invalid="ignore"):
        inside = ((w >= params["w_min_m"]) & (w <= params["w_max_m"])
                  & (np.abs(s - params["camera_s_m"]) <= (w - params["camera_w_m"]) * tan + 1e-9)
                  & (s >= params["s_min_m"]) & (s <= params["s_max_m"])
                  & (h >= params["h_min_m"]) & (h <= params["h_max_m"])
                  & (p[..., 2] >= params["z_min_m"]) & (p[..., 2] <= params["z_max_m"]))
    return inside
