"""Vectorised ray casting of the scene, the body and the markers (camera frame).

One ray per pixel through the pixel centre, undistorted with the Brown model of the intrinsics
(:func:`kinegait.stages.common.camera.ray_table`, libfreenect2 pixel convention), written as
``d = (x, y, 1)`` so that the ray parameter equals the depth Z. Geometry:

* planes (floor, back wall, ceiling) and lab-aligned boxes (furniture): analytic, rendered once;
* body capsules (Inigo Quilez's ray-capsule intersection) and oriented trunk boxes (slab method in
  the box frame), each only inside its projected bounding box, z-buffered against the scene;
* markers and distractors as spheres, 3 x 3 supersampled per pixel inside their bounding box, so
  that each pixel gets its visible coverage fraction (partial occlusion by the body included).

Outputs per frame: Z (m, ``inf`` = no surface), ``cos_theta`` (cosine of the incidence angle
between the surface normal and the viewing ray), albedo, and per sphere its pixel footprint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from kinegait.stages.common.camera import camera_to_pixel, ray_table
from kinegait.stages.source.simulator.body import Primitives
from kinegait.stages.source.simulator.scene import Scene

from kinegait.trial import Intrinsics

SUPERSAMPLE = 3


@dataclass
class RayGrid:
    """Per-pixel rays (H, W, 3) with z = 1 and their derivatives per pixel along u and v."""

    d: np.ndarray
    du: np.ndarray
    dv: np.ndarray
    intr: Intrinsics

    @classmethod
    def create(cls, intr: Intrinsics, width: int = 512, height: int = 424) -> RayGrid:
        t = ray_table(intr, width, height)
        d = np.concatenate([t, np.ones((*t.shape[:2], 1))], axis=-1)
        du = np.zeros_like(d)
        dv = np.zeros_like(d)
        du[..., :2] = np.gradient(t, axis=1)
        dv[..., :2] = np.gradient(t, axis=0)
        return cls(d, du, dv, intr)

    @property
    def shape(self) -> tuple[int, int]:
        return self.d.shape[0], self.d.shape[1]

    def __post_init__(self) -> None:
        # float32 copies for the body ray casting (1 um precision at 3 m is plenty, half the memory traffic)
        self.x = np.ascontiguousarray(self.d[..., 0], dtype=np.float32)
        self.y = np.ascontiguousarray(self.d[..., 1], dtype=np.float32)
        self.nrm = np.linalg.norm(self.d, axis=-1).astype(np.float32)
        self.rdrd = self.nrm * self.nrm
        self._pad_cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._lin_cache: dict[int, np.ndarray] = {}  # padded_linear's tables

    def padded(self, pad: int, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Ray tables padded by ``pad`` px (edge values; cached) and Z padded with inf."""
        cache = self._pad_cache
        if pad not in cache:
            w = ((pad, pad), (pad, pad), (0, 0))
            cache[pad] = (np.pad(self.d, w, mode="edge"), np.pad(self.du, w, mode="edge"), np.pad(self.dv, w, mode="edge"))
        zp = np.full((Z.shape[0] + 2 * pad, Z.shape[1] + 2 * pad), np.inf)
        zp[pad:-pad, pad:-pad] = Z
        return (*cache[pad], zp)

    def padded_linear(self, pad: int) -> np.ndarray:
        """The ray table padded by ``pad`` px, extended linearly beyond the image by its edge
        derivatives (where a disc cut by the border would lie: its full area; cached)."""
        if pad not in self._lin_cache:
            H, W = self.shape
            w = ((pad, pad), (pad, pad), (0, 0))
            d = np.pad(self.d, w, mode="edge")
            du, dv = np.pad(self.du, w, mode="edge"), np.pad(self.dv, w, mode="edge")
            j = np.arange(W + 2 * pad)
            i = np.arange(H + 2 * pad)
            off_u = np.where(j < pad, j - pad, np.where(j >= pad + W, j - (pad + W - 1), 0))
            off_v = np.where(i < pad, i - pad, np.where(i >= pad + H, i - (pad + H - 1), 0))
            self._lin_cache[pad] = d + off_u[None, :, None] * du + off_v[:, None, None] * dv
        return self._lin_cache[pad]


@dataclass
class StaticImage:
    z: np.ndarray        # (H, W) m, inf where no surface
    cos: np.ndarray      # (H, W)
    albedo: np.ndarray   # (H, W)


def _ray_aabb(d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry t and cos(incidence) of rays from the origin into an axis-aligned box (camera frame)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = lo * inv
        t2 = hi * inv
    tmin = np.minimum(t1, t2)
    tmax = np.maximum(t1, t2)
    tmin = np.nan_to_num(tmin, nan=-np.inf)
    tmax = np.nan_to_num(tmax, nan=np.inf)
    t_in = tmin.max(axis=-1)
    axis = tmin.argmax(axis=-1)
    t_out = tmax.min(axis=-1)
    hit = (t_in <= t_out) & (t_in > 0)
    comp = np.take_along_axis(d, axis[..., None], axis=-1)[..., 0]
    cos = np.abs(comp) / np.linalg.norm(d, axis=-1)
    return np.where(hit, t_in, np.inf), cos


def render_static(scene: Scene, rays: RayGrid) -> StaticImage:
    """Floor, back wall, ceiling and furniture (the static background)."""
    d = rays.d
    H_cam = float(scene.camera.position_lab_m[2])
    D = -float(scene.camera.position_lab_m[1])
    norm = np.linalg.norm(d, axis=-1)
    y = d[..., 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(y > 1e-9, H_cam / y, np.inf)
        t_ceil = np.where(y < -1e-9, (H_cam - scene.ceiling_z_m) / y, np.inf)
    t_wall = np.full(y.shape, D + scene.wall_y_m)
    z = np.stack([t_floor, t_ceil, t_wall])
    cos = np.stack([np.abs(y) / norm, np.abs(y) / norm, 1.0 / norm])
    alb = np.array([scene.floor_albedo, scene.ceiling_albedo, scene.wall_albedo])
    k = np.argmin(z, axis=0)
    Z = np.take_along_axis(z, k[None], 0)[0]
    C = np.take_along_axis(cos, k[None], 0)[0]
    A = alb[k]
    for box in scene.boxes:
        corners = np.array([[x, yy, zz] for x in (box.lo[0], box.hi[0]) for yy in (box.lo[1], box.hi[1])
                            for zz in (box.lo[2], box.hi[2])])
        cc = scene.camera.to_camera(corners)
        t, c = _ray_aabb(d, cc.min(axis=0), cc.max(axis=0))
        closer = t < Z
        Z = np.where(closer, t, Z)
        C = np.where(closer, c, C)
        A = np.where(closer, box.albedo, A)
    return StaticImage(Z.astype(np.float32), C.astype(np.float32), np.asarray(A, np.float32))


# ------------------------------------------------------------------------------- body primitives
def _ray_capsule(x: np.ndarray, y: np.ndarray, nrm: np.ndarray, A: np.ndarray, B: np.ndarray, r: float,
                 rdrd: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit t (= Z) and cos(incidence) of rays d = (x, y, 1) from the origin with capsule A-B, radius r.

    Inigo Quilez, "Capsule - ray intersection" (iquilezles.org/articles/intersectors), generalised to
    unnormalised rays; computed densely (cylinder part and both end spheres, nearest wins). Scalars
    are Python floats so that float32 ray arrays stay float32 (NEP 50).
    """
    ax, ay, az = (float(v) for v in A)
    bx, by, bz = (float(v) for v in B)
    r = float(r)
    dx, dy, dz = bx - ax, by - ay, bz - az
    baba = dx * dx + dy * dy + dz * dz
    baoa = -(dx * ax + dy * ay + dz * az)
    oaoa = ax * ax + ay * ay + az * az
    if rdrd is None:
        rdrd = nrm * nrm
    inf = np.float32(np.inf)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        bard = x * dx + y * dy + dz
        rdoa = -(x * ax + y * ay + az)
        a = baba * rdrd - bard * bard
        b = baba * rdoa - baoa * bard
        c = baba * oaoa - baoa * baoa - r * r * baba
        tc = (-b - np.sqrt(b * b - a * c)) / a
        yy = baoa + tc * bard
        t = np.where((yy > 0) & (yy < baba) & (tc > 0), tc, inf)
        for px_, py_, pz_ in ((ax, ay, az), (bx, by, bz)):
            bc = -(x * px_ + y * py_ + pz_)
            cc = px_ * px_ + py_ * py_ + pz_ * pz_ - r * r
            ts = (-bc - np.sqrt(bc * bc - rdrd * cc)) / rdrd
            np.fmin(t, np.where(ts > 0, ts, inf), out=t)
        # normal at the hit: p - closest point on the axis (|n| = r)
        px, py = x * t, y * t
        sp = np.clip(((px - ax) * dx + (py - ay) * dy + (t - az) * dz) * (1.0 / baba), 0.0, 1.0)
        cos = np.abs((px - ax - sp * dx) * x + (py - ay - sp * dy) * y + (t - az - sp * dz)) / (r * nrm)
    return t, cos


def _ray_obb(x: np.ndarray, y: np.ndarray, nrm: np.ndarray, c: np.ndarray, axes: np.ndarray, half: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Rays d = (x, y, 1) from the origin against an oriented box (rows of ``axes`` = unit box axes):
    slab method in the box frame."""
    t_in = np.full(x.shape, -np.inf, np.float32)
    t_out = np.full(x.shape, np.inf, np.float32)
    comp_in = np.zeros(x.shape, np.float32)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for k in range(3):
            a0, a1, a2 = (float(v) for v in axes[k])
            dk = x * a0 + y * a1 + a2
            ok = -float(c @ axes[k])
            hk = float(half[k])
            inv = 1.0 / dk
            t1 = (-hk - ok) * inv
            t2 = (hk - ok) * inv
            lo = np.fmin(t1, t2)
            hi = np.fmax(t1, t2)
            better = lo > t_in
            t_in = np.where(better, lo, t_in)
            comp_in = np.where(better, np.abs(dk), comp_in)
            t_out = np.fmin(t_out, hi)
    hit = (t_in <= t_out) & (t_in > 0)
    return np.where(hit, t_in, np.float32(np.inf)), comp_in / nrm


_CUBE = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)


def primitive_windows(prims_cam: Primitives, intr: Intrinsics, W: int, H: int, margin: int = 2) -> np.ndarray:
    """Pixel windows (n_prims, T, 4) = (u0, u1, v0, v1) of every primitive in every frame, all
    frames at once (u0 = -1: not in view). Capsules first, then boxes (the order of ``prims_cam``)."""
    corner_sets = []
    for _n, Aa, Bb, r, _al in prims_cam.capsules:
        lo = np.minimum(Aa, Bb) - r
        hi = np.maximum(Aa, Bb) + r
        corner_sets.append(lo[:, None, :] + (_CUBE[None] + 1) * 0.5 * (hi - lo)[:, None, :])
    for _n, cc, axes, half, _al in prims_cam.boxes:
        corner_sets.append(cc[:, None, :] + np.einsum("kj,tjl->tkl", _CUBE * half, axes))
    out = np.full((len(corner_sets), corner_sets[0].shape[0] if corner_sets else 0, 4), -1, np.int64)
    for q, cs in enumerate(corner_sets):
        z = cs[..., 2]
        front = (z > 0.05).all(axis=1) & np.isfinite(cs).all(axis=(1, 2))
        partly = (z > 0.05).any(axis=1) & ~front
        with np.errstate(invalid="ignore"):
            uv = camera_to_pixel(np.where(np.isfinite(cs), cs, 1.0), intr)
        u0 = np.floor(np.nanmin(uv[..., 0], axis=1)) - margin
        u1 = np.ceil(np.nanmax(uv[..., 0], axis=1)) + margin + 1
        v0 = np.floor(np.nanmin(uv[..., 1], axis=1)) - margin
        v1 = np.ceil(np.nanmax(uv[..., 1], axis=1)) + margin + 1
        win = np.stack([np.clip(u0, 0, W), np.clip(u1, 0, W), np.clip(v0, 0, H), np.clip(v1, 0, H)], axis=1)
        win = np.where(partly[:, None], np.array([0, W, 0, H]), win)
        empty = ~(front | partly) | (win[:, 0] >= win[:, 1]) | (win[:, 2] >= win[:, 3])
        win[empty] = -1
        out[q] = win.astype(np.int64)
    return out


def render_body(prims_cam: Primitives, i: int, rays: RayGrid, Z: np.ndarray, C: np.ndarray, A: np.ndarray,
                windows: np.ndarray) -> tuple[int, int, int, int] | None:
    """Z-buffer frame ``i`` of the body primitives (camera frame) into Z, C, A (modified in place).

    ``windows`` from :func:`primitive_windows`. Returns the union (v0, v1, u0, u1) of the windows
    drawn (None: body not in view).
    """
    H, W = rays.shape
    union = [H, 0, W, 0]
    nc = len(prims_cam.capsules)
    # All capsules in one vectorised pass over the concatenated rays of their windows (per-call
    # numpy overhead, not pixel count, dominates: ~19 k rays per frame for a subject at 2.75 m).
    pix_l, q_l = [], []
    for q, (_n, Aa, Bb, _r, _al) in enumerate(prims_cam.capsules):
        u0, u1, v0, v1 = (int(x) for x in windows[q, i])
        if u0 < 0 or not (np.isfinite(Aa[i]).all() and np.isfinite(Bb[i]).all()):
            continue
        pix_l.append((np.arange(v0, v1)[:, None] * W + np.arange(u0, u1)[None, :]).ravel())
        q_l.append(q)
        union[0], union[1] = min(union[0], v0), max(union[1], v1)
        union[2], union[3] = min(union[2], u0), max(union[3], u1)
    if pix_l:
        counts = np.array([len(x) for x in pix_l])
        pix = np.concatenate(pix_l)
        qi = np.repeat(np.arange(len(q_l)), counts)
        sel_q = np.array(q_l)
        Aq = np.array([prims_cam.capsules[q][1][i] for q in sel_q], np.float32)[qi]
        Bq = np.array([prims_cam.capsules[q][2][i] for q in sel_q], np.float32)[qi]
        rq = np.array([prims_cam.capsules[q][3] for q in sel_q], np.float32)[qi]
        albq = np.array([prims_cam.capsules[q][4] for q in sel_q], np.float32)[qi]
        t, cos = _ray_capsules(rays.x.ravel()[pix], rays.y.ravel()[pix], rays.nrm.ravel()[pix],
                               rays.rdrd.ravel()[pix], Aq, Bq, rq)
        # Nearest capsule per pixel: scatter-min into the z-buffer itself (ties: any of the equals).
        Zf, Cf, Af = Z.reshape(-1), C.reshape(-1), A.reshape(-1)
        np.minimum.at(Zf, pix, t.astype(Zf.dtype, copy=False))
        won = t == Zf[pix]
        pw = pix[won]
        Cf[pw] = cos[won]
        Af[pw] = albq[won]
    for q, (_n, cc, axes, half, alb) in enumerate(prims_cam.boxes, start=nc):
        u0, u1, v0, v1 = (int(x) for x in windows[q, i])
        if u0 < 0:
            continue
        c, ax = cc[i], axes[i]
        if not (np.isfinite(c).all() and np.isfinite(ax).all()):
            continue
        t, cos = _ray_obb(rays.x[v0:v1, u0:u1], rays.y[v0:v1, u0:u1], rays.nrm[v0:v1, u0:u1], c, ax, half)
        _zmerge(Z, C, A, (v0, v1, u0, u1), t, cos, alb)
        union[0], union[1] = min(union[0], v0), max(union[1], v1)
        union[2], union[3] = min(union[2], u0), max(union[3], u1)
    return (union[0], union[1], union[2], union[3]) if union[0] < union[1] else None


def _ray_capsules(x: np.ndarray, y: np.ndarray, nrm: np.ndarray, rdrd: np.ndarray, A: np.ndarray, B: np.ndarray,
                  r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_ray_capsule` with one capsule (A (N, 3), B (N, 3), r (N,)) per ray."""
    inf = np.float32(np.inf)
    ax, ay, az = A[:, 0], A[:, 1], A[:, 2]
    bx, by, bz = B[:, 0], B[:, 1], B[:, 2]
    dx, dy, dz = bx - ax, by - ay, bz - az
    baba = dx * dx + dy * dy + dz * dz
    baoa = -(dx * ax + dy * ay + dz * az)
    oaoa = ax * ax + ay * ay + az * az
    r2 = r * r
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        bard = x * dx + y * dy + dz
        rdoa = -(x * ax + y * ay + az)
        a = baba * rdrd - bard * bard
        b = baba * rdoa - baoa * bard
        c = baba * oaoa - baoa * baoa - r2 * baba
        tc = (-b - np.sqrt(b * b - a * c)) / a
        yy = baoa + tc * bard
        t = np.where((yy > 0) & (yy < baba) & (tc > 0), tc, inf)
        for px_, py_, pz_ in ((ax, ay, az), (bx, by, bz)):
            bc = -(x * px_ + y * py_ + pz_)
            cc = px_ * px_ + py_ * py_ + pz_ * pz_ - r2
            ts = (-bc - np.sqrt(bc * bc - rdrd * cc)) / rdrd
            np.fmin(t, np.where(ts > 0, ts, inf), out=t)
        px, py = x * t, y * t
        sp = np.clip(((px - ax) * dx + (py - ay) * dy + (t - az) * dz) / baba, 0.0, 1.0)
        cos = np.abs((px - ax - sp * dx) * x + (py - ay - sp * dy) * y + (t - az - sp * dz)) / (r * nrm)
    return t, cos


def _zmerge(Z: np.ndarray, C: np.ndarray, A: np.ndarray, win: tuple[int, int, int, int], t: np.ndarray,
            cos: np.ndarray, alb: float) -> None:
    v0, v1, u0, u1 = win
    shape = (v1 - v0, u1 - u0)
    t = t.reshape(shape)
    zs = Z[v0:v1, u0:u1]
    closer = t < zs
    if not closer.any():
        return
    np.copyto(zs, t, where=closer)
    np.copyto(C[v0:v1, u0:u1], cos.reshape(shape), where=closer)
    np.copyto(A[v0:v1, u0:u1], alb, where=closer)


# ------------------------------------------------------------------------------- spheres (markers)
@dataclass
class SphereFootprint:
    """Where one sphere (marker or distractor) shows in a frame."""

    window: tuple[int, int, int, int]  # v0, v1, u0, u1
    coverage: np.ndarray  # visible coverage fraction per pixel of the window, 0..1
    rho_px: np.ndarray    # distance of each window pixel centre from the projected centre, px
    radius_px: float      # projected radius, px
    visible_fraction: float  # unoccluded share of the disc; beyond the image's border not meaningful (edge rays)
    center_px: tuple[float, float]
    #: unoccluded share of the disc inside the image: what the camera sees of it (a disc cut by the
    #: border whose in-image part is hidden has visible_fraction up to 1 but seen_fraction 0)
    seen_fraction: float = 0.0


def _subpixel_rays(d: np.ndarray, gu: np.ndarray, gv: np.ndarray, offs: np.ndarray) -> np.ndarray:
    """Supersampled ray directions (..., S, S, 3) of pixels (..., 3) with their derivatives along u
    and v (``gu``, ``gv``), at the sub-pixel offsets ``offs`` (S,) px: index -3 along v, -2 along u."""
    return (d[..., None, None, :] + offs[:, None] * gu[..., None, None, :]
            + offs[:, None, None] * gv[..., None, None, :])


def render_spheres(centers: np.ndarray, radii: np.ndarray, rays: RayGrid, Z: np.ndarray, pad_px: int = 3
                   ) -> list[SphereFootprint | None]:
    """:func:`render_sphere` for K spheres at once (one vectorised pass over equal-size windows)."""
    H, W = rays.shape
    K = len(centers)
    out: list[SphereFootprint | None] = [None] * K
    ok = np.isfinite(centers).all(axis=1) & (centers[:, 2] > radii + 0.05)
    if not ok.any():
        return out
    idx = np.flatnonzero(ok)
    C = centers[idx]
    Rr = radii[idx]
    uv = camera_to_pixel(C, rays.intr)
    r_px = rays.intr.fx * Rr / np.sqrt(np.maximum(np.einsum("ij,ij->i", C, C) - Rr * Rr, 1e-9))
    good = np.isfinite(uv).all(axis=1) & (uv[:, 0] > -20) & (uv[:, 0] < W + 20) & (uv[:, 1] > -20) & (uv[:, 1] < H + 20)
    if not good.any():
        return out
    idx, C, Rr, uv, r_px = idx[good], C[good], Rr[good], uv[good], r_px[good]
    ext = int(np.ceil(r_px.max())) + pad_px
    P = ext + 22
    dpad, gupad, gvpad, zpad = rays.padded(P, Z)
    n = 2 * ext + 1
    cu = np.floor(uv[:, 0]).astype(int)
    cv = np.floor(uv[:, 1]).astype(int)
    jj = np.arange(n) - ext
    rows = (cv[:, None] + jj[None, :] + P)  # (k, n)
    cols = (cu[:, None] + jj[None, :] + P)
    d = dpad[rows[:, :, None], cols[:, None, :]]  # (k, n, n, 3)
    gu = gupad[rows[:, :, None], cols[:, None, :]]
    gv = gvpad[rows[:, :, None], cols[:, None, :]]
    zb = zpad[rows[:, :, None], cols[:, None, :]]
    offs = (np.arange(SUPERSAMPLE) + 0.5) / SUPERSAMPLE - 0.5
    sub = _subpixel_rays(d, gu, gv, offs)
    a = np.einsum("...k,...k->...", sub, sub)
    b = np.einsum("...k,...k->...", sub, C[:, None, None, None, None, :])
    c = (np.einsum("ij,ij->i", C, C) - Rr * Rr)[:, None, None, None, None]
    h = b * b - a * c
    hit = h >= 0
    t = (b - np.sqrt(np.where(hit, h, 0.0))) / a
    vis = hit & (t < zb[..., None, None])
    cov_all = hit.mean(axis=(3, 4))
    cov = vis.mean(axis=(3, 4))
    rho_all = np.hypot((cols - P)[:, None, :] - uv[:, 0, None, None], (rows - P)[:, :, None] - uv[:, 1, None, None])
    tot = cov_all.sum(axis=(1, 2))
    fracs = np.where(tot > 0, cov.sum(axis=(1, 2)) / np.maximum(tot, 1e-12), 0.0)
    # Beyond the image the padded ray table repeats its edge rays (and the z-buffer hides nothing),
    # so the coverage there is no part of the disc. The seen share is the in-image visible coverage
    # over the disc's whole area, for a disc cut by the border from rays extended linearly beyond it.
    in_img = (((rows - P) >= 0) & ((rows - P) < H))[:, :, None] & (((cols - P) >= 0) & ((cols - P) < W))[:, None, :]
    area = tot.copy()
    cut = np.flatnonzero(~in_img.all(axis=(1, 2)))
    if len(cut):
        dl = rays.padded_linear(P)
        for q in cut.tolist():
            sq = _subpixel_rays(dl[rows[q][:, None], cols[q][None, :]], gu[q], gv[q], offs)
            aq = np.einsum("...k,...k->...", sq, sq)
            bq = sq @ C[q]
            area[q] = (bq * bq - aq * c[q, 0, 0, 0, 0] >= 0).mean(axis=(2, 3)).sum()
    seen = np.where(area > 0, np.minimum((cov * in_img).sum(axis=(1, 2)) / np.maximum(area, 1e-12), 1.0), 0.0)
    for q in range(len(idx)):
        v0, u0 = cv[q] - ext, cu[q] - ext
        v0c, v1c, u0c, u1c = max(v0, 0), min(v0 + n, H), max(u0, 0), min(u0 + n, W)
        if v0c >= v1c or u0c >= u1c:
            continue
        sl = (slice(v0c - v0, v1c - v0), slice(u0c - u0, u1c - u0))
        out[idx[q]] = SphereFootprint((v0c, v1c, u0c, u1c), cov[q][sl], rho_all[q][sl], float(r_px[q]),
                                      float(fracs[q]), (float(uv[q, 0]), float(uv[q, 1])), float(seen[q]))
    return out


def render_sphere(center: np.ndarray, radius: float, rays: RayGrid, Z: np.ndarray, pad_px: int = 4) -> SphereFootprint | None:
    """Supersampled footprint of a sphere (camera frame), occluded by surfaces nearer than it in Z."""
    if not np.isfinite(center).all() or center[2] <= radius + 0.05:
        return None
    H, W = rays.shape
    uv = camera_to_pixel(center, rays.intr)
    if not np.isfinite(uv).all():
        return None
    r_px = float(rays.intr.fx * radius / np.sqrt(max(center @ center - radius * radius, 1e-9)))
    ext = int(np.ceil(r_px)) + pad_px
    u0, u1 = int(np.floor(uv[0])) - ext, int(np.ceil(uv[0])) + ext + 1
    v0, v1 = int(np.floor(uv[1])) - ext, int(np.ceil(uv[1])) + ext + 1
    u0c, u1c, v0c, v1c = max(u0, 0), min(u1, W), max(v0, 0), min(v1, H)
    if u0c >= u1c or v0c >= v1c:
        return None
    d = rays.d[v0c:v1c, u0c:u1c]
    gu = rays.du[v0c:v1c, u0c:u1c]
    gv = rays.dv[v0c:v1c, u0c:u1c]
    offs = (np.arange(SUPERSAMPLE) + 0.5) / SUPERSAMPLE - 0.5
    # (h, w, S, S, 3) sub-rays by local linearisation of the ray table
    sub = (d[:, :, None, None, :] + offs[None, None, None, :, None] * gu[:, :, None, None, :]
           + offs[None, None, :, None, None] * gv[:, :, None, None, :])
    a = np.einsum("...k,...k->...", sub, sub)
    b = sub @ center
    c = center @ center - radius * radius
    h = b * b - a * c
    hit = h >= 0
    t = (b - np.sqrt(np.where(hit, h, 0.0))) / a
    zb = Z[v0c:v1c, u0c:u1c][:, :, None, None]
    vis = hit & (t < zb)
    cov_all = hit.mean(axis=(2, 3))
    cov = vis.mean(axis=(2, 3))
    vv, uu = np.mgrid[v0c:v1c, u0c:u1c]
    rho = np.hypot(uu - uv[0], vv - uv[1])
    tot = float(cov_all.sum())
    frac = float(cov.sum() / tot) if tot > 0 else 0.0
    # the window is clipped to the image: both shares are of the disc's in-image part
    return SphereFootprint((v0c, v1c, u0c, u1c), cov, rho, r_px, frac, (float(uv[0]), float(uv[1])), frac)
