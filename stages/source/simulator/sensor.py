"""Kinect v2 sensor model: turns rendered geometry into uint16 depth (mm) and IR (counts).

Every number below is sourced (``../shared/reference/kinect_v2.md`` section numbers in brackets):

* **Axial noise** (Fankhauser et al. 2015, ICAR, doi:10.1109/ICAR.2015.7251485) [2.1]:
  ``sigma_z(z, theta) [mm] = 1.5 - 0.5 z + 0.3 z^2 + 0.1 z^1.5 theta^2 / (pi/2 - theta)^2``, z in m,
  theta = incidence angle; Gaussian, independent per pixel and frame [2.3 item 1].
* **Lateral noise**: sigma_L = 1.6 (Fankhauser et al. 2015, as implemented in several codebases;
  unit ambiguous [2.1]; taken here as mm on the surface, i.e. ``1.6 fx / z_mm`` px): an edge pixel
  takes its far neighbour's value with probability P(|N(0, sigma_L px)| > 0.5) [2.3 item 2].
* **Flying (mixed) pixels** at depth discontinuities (jump and second difference > 50 mm,
  libfreenect2 ``edge_close_delta``; slanted surfaces such as the floor are not edges) take a value
  between foreground and background (Sarbolandi et al. 2015, CVIU 139:1; Lachat et al. 2015)
  [2.2, 2.3 item 5]; with ``edge_filter`` they are zeroed instead, like libfreenect2's edge-aware
  filter [1.4].
* **Range**: depth 0 outside (500, 4500] mm (libfreenect2 MinDepth/MaxDepth) [1.1, 2.3 item 3].
* **IR**: ``I = k albedo cos(theta) / z^2`` (diffuse reflection of the active illumination, 1/z^2
  falloff and cos theta [2.3 item 11]) with shot noise ``sqrt(gain I)`` plus read noise. ``k`` is set
  so a 0.5-albedo surface at 2.75 m reads ~1500 counts (the MS sample assumes a scene average of
  0.08 full scale ~5200 counts [1.1]; our value is an assumption, a dimmer indoor scene).
* **Low-amplitude invalidation**: depth 0 where IR < 53 counts (libfreenect2 ab_threshold 10 on
  the summed amplitude of 3 frequencies, ir = mean amplitude x 16: 16 x 10 / 3 = 53) [1.4].
* **Retro-reflective markers**: saturated pixels read IR = 65535 and depth 0 (libfreenect2
  saturation path) [1.4, 1.5]; partial coverage mixes (``marker_gain`` x full scale x coverage, so a
  pixel saturates from ~1/gain coverage), a halo decays outside the disc (``halo_*``, assumed), the
  depth is also 0 in a ring of ``ring_px`` around the disc (mixed ToF samples, edge filter) [1.5,
  2.3 item 10]; optional hollow markers (dark core, bright rim) seen at close range
  (iai_kinect2#398) [1.5].
* **Timing**: 30 Hz, device ticks of 0.125 ms (266-267 ticks per frame) [1.1]; timestamp jitter
  (Gaussian, ``jitter_us``; assumed 0.5 ms) and dropped frames (independent, ``drop_prob``; a
  USB 3 host that cannot keep up drops whole frames).

Random numbers come from banks of pre-drawn standard normal / uniform fields read at random
offsets (marginally i.i.d. per pixel and frame, ~20x faster than drawing 2 x 217 k normals a frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from kinegait.stages.source.simulator.render import SphereFootprint

SATURATED = 65535
#: ab_threshold 10 (summed amplitude) x ab_output_multiplier 16 / 3 frequencies [kinect_v2.md 1.4]
IR_INVALID_BELOW = 16.0 * 10.0 / 3.0
MIN_DEPTH_MM = 500.0
MAX_DEPTH_MM = 4500.0
TICK_US = 125.0


def fankhauser_sigma_mm(z_m: np.ndarray, theta_rad: np.ndarray) -> np.ndarray:
    """Axial noise std (mm) of Fankhauser et al. 2015 (indoor model) for depth z (m) and incidence theta (rad)."""
    z = np.asarray(z_m)
    th = np.clip(np.asarray(theta_rad), 0.0, np.radians(85.0))
    q = th / (np.pi / 2 - th)
    return 1.5 - 0.5 * z + 0.3 * z * z + 0.1 * z * np.sqrt(z) * q * q


@dataclass(frozen=True)
class SensorParams:
    """Switches and constants of the sensor model (see the module docstring for sources)."""

    axial_noise: bool = True
    lateral_noise: bool = True
    flying_pixels: bool = True
    edge_filter: bool = False
    ir_noise: bool = True
    lateral_sigma_mm: float = 1.6
    edge_delta_mm: float = 50.0
    flying_prob: float = 0.5
    ir_k: float = 1500.0 * 2.75 ** 2 / 0.5  # counts m^2
    ir_shot_gain: float = 4.0  # counts per count (assumed)
    ir_read_noise: float = 8.0  # counts (assumed)
    ir_ambient: float = 20.0  # counts (assumed)
    marker_gain: float = 3.0
    halo_amplitude: float = 0.25  # fraction of full scale at the disc edge (assumed)
    halo_width_px: float = 0.8
    ring_px: float = 1.0
    hollow_markers: bool = False
    hollow_min_radius_px: float = 3.0
    hollow_core_fraction: float = 0.5
    hollow_core_counts: float = 2500.0


class NoiseBank:
    """Pre-drawn N(0, 1) and U(0, 1) fields read at random offsets (see module docstring)."""

    def __init__(self, rng: np.random.Generator, n_pixels: int, n_fields: int = 6) -> None:
        self.n = n_pixels
        self.rng = rng
        self.normal = rng.standard_normal((n_fields, 2 * n_pixels), dtype=np.float32)
        self.uniform = rng.random((n_fields, 2 * n_pixels), dtype=np.float32)

    def _pick(self, bank: np.ndarray) -> np.ndarray:
        k = int(self.rng.integers(bank.shape[0]))
        off = int(self.rng.integers(self.n))
        return bank[k, off:off + self.n]

    def normal_field(self) -> np.ndarray:
        f = self._pick(self.normal)
        return -f if self.rng.random() < 0.5 else f

    def uniform_field(self) -> np.ndarray:
        return self._pick(self.uniform)


def frame_times(n_frames: int, rate_hz: float, rng: np.random.Generator, jitter_us: float = 500.0,
                drop_prob: float = 0.01, start_us: int = 1_000_000) -> tuple[np.ndarray, np.ndarray]:
    """Device timestamps (us, multiples of the 0.125 ms tick) and the kept-frame mask.

    Nominal period 1/rate; Gaussian jitter; each frame independently dropped with ``drop_prob``.
    """
    nominal = start_us + np.arange(n_frames) * 1e6 / rate_hz
    ts = nominal + (rng.normal(0.0, jitter_us, n_frames) if jitter_us > 0 else 0.0)
    ts = np.round(ts / TICK_US) * TICK_US
    for i in np.flatnonzero(np.diff(ts) <= 0):  # only with jitter comparable to the period
        ts[i + 1] = max(ts[i + 1], ts[i] + TICK_US)
    keep = rng.random(n_frames) >= drop_prob if drop_prob > 0 else np.ones(n_frames, bool)
    keep[0] = True
    return ts.astype(np.int64), keep


def _far_neighbour(zmm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Largest 4-neighbour depth, its direction code (1: +u, 2: -u, 3: +v, 4: -v), and the larger
    absolute second difference along u or v (a discontinuity, not a slanted surface such as the
    floor at a grazing angle, has a large second difference) per pixel."""
    H, W = zmm.shape
    far = np.full_like(zmm, -np.inf)
    far_dir = np.zeros(zmm.shape, np.int8)
    nbs = []
    for k, (dy, dx) in enumerate(((0, 1), (0, -1), (1, 0), (-1, 0)), start=1):
        nb = zmm.copy()  # edge-replicated borders: no discontinuity at the image border
        ys = slice(max(dy, 0), H + min(dy, 0))
        yd = slice(max(-dy, 0), H + min(-dy, 0))
        xs = slice(max(dx, 0), W + min(dx, 0))
        xd = slice(max(-dx, 0), W + min(-dx, 0))
        nb[yd, xd] = zmm[ys, xs]
        nbs.append(nb)
        better = nb > far
        far = np.where(better, nb, far)
        far_dir = np.where(better, k, far_dir).astype(np.int8)
    sd = np.maximum(np.abs(nbs[0] + nbs[1] - 2 * zmm), np.abs(nbs[2] + nbs[3] - 2 * zmm))
    return far, far_dir, sd


_DY = np.array([0, 0, 0, 1, -1])
_DX = np.array([0, 1, -1, 0, 0])


class Sensor:
    """The sensor model of one trial: the static background's terms are computed once; per frame
    only the window where the body is drawn is recomputed (see the module docstring for sources)."""

    def __init__(self, static_z: np.ndarray, static_cos: np.ndarray, static_albedo: np.ndarray,
                 p: SensorParams, bank: NoiseBank, fx: float) -> None:
        self.p, self.bank, self.fx = p, bank, fx
        self.H, self.W = static_z.shape
        self.zmm_s, self.sig_s, self.ir_s, self.irsd_s, self.valid_s = self._terms(static_z, static_cos, static_albedo)
        far, fdir, sd = _far_neighbour(self.zmm_s)
        self.edges_s = self._edges(self.zmm_s, far, fdir, sd, 0, 0)

    def with_bank(self, bank: NoiseBank) -> Sensor:
        """A copy sharing the static terms, drawing its noise from ``bank``."""
        import copy

        other = copy.copy(self)
        other.bank = bank
        other.__dict__.pop("_buf", None)
        return other

    def _terms(self, Z: np.ndarray, cos: np.ndarray, albedo: np.ndarray):
        p = self.p
        valid = np.isfinite(Z)
        z = np.where(valid, Z, 10.0).astype(np.float32)
        zmm = z * np.float32(1000.0)
        cos = cos.astype(np.float32)
        albedo = albedo.astype(np.float32)
        theta = np.arccos(np.clip(cos, 1e-3, 1.0))
        sig = fankhauser_sigma_mm(z, theta).astype(np.float32) if p.axial_noise else np.zeros_like(zmm)
        ir = np.where(valid, p.ir_k * albedo * np.clip(cos, 0.0, 1.0) / (z * z) + p.ir_ambient, p.ir_ambient)
        irsd = np.sqrt(p.ir_shot_gain * ir + p.ir_read_noise ** 2) if p.ir_noise else np.zeros_like(ir)
        valid &= ir >= IR_INVALID_BELOW  # low amplitude (libfreenect2 ab_threshold)
        return zmm, sig, ir.astype(np.float32), irsd.astype(np.float32), valid

    def _edges(self, zmm: np.ndarray, far: np.ndarray, fdir: np.ndarray, sd: np.ndarray, v0: int, u0: int):
        e = ((far - zmm) > self.p.edge_delta_mm) & (sd > self.p.edge_delta_mm)
        ey, ex = np.nonzero(e)
        return ey + v0, ex + u0, far[ey, ex], fdir[ey, ex], zmm[ey, ex]

    def frame(self, Z: np.ndarray, cos: np.ndarray, albedo: np.ndarray, window: tuple[int, int, int, int] | None,
              spheres: list[SphereFootprint], out_depth: np.ndarray | None = None,
              out_ir: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Depth (uint16 mm) and IR (uint16 counts) of one frame; ``window`` = where the body was drawn.

        ``out_depth`` / ``out_ir``: (H, W) uint16 arrays to write into (avoids allocations)."""
        p, H, W = self.p, self.H, self.W
        if not hasattr(self, "_buf"):
            self._buf = (np.empty((H, W), np.float32), np.empty((H, W), np.float32), np.empty((H, W), bool))
        depth, ir, valid = self._buf
        nz = self.bank.normal_field().reshape(H, W)
        ni = self.bank.normal_field().reshape(H, W)
        np.multiply(self.sig_s, nz, out=depth)
        depth += self.zmm_s
        np.multiply(self.irsd_s, ni, out=ir)
        ir += self.ir_s
        np.copyto(valid, self.valid_s)
        ey, ex, far, fdir, zfg = self.edges_s
        if window is not None:
            v0, v1, u0, u1 = window
            zmm_w, sig_w, ir_w, irsd_w, valid_w = self._terms(Z[v0:v1, u0:u1], cos[v0:v1, u0:u1], albedo[v0:v1, u0:u1])
            depth[v0:v1, u0:u1] = zmm_w + sig_w * nz[v0:v1, u0:u1]
            ir[v0:v1, u0:u1] = ir_w + irsd_w * ni[v0:v1, u0:u1]
            valid[v0:v1, u0:u1] = valid_w
            # Edges: static ones outside the window, recomputed ones inside (1 px context).
            out = ~((ey >= v0) & (ey < v1) & (ex >= u0) & (ex < u1))
            a0, a1, b0, b1 = max(v0 - 1, 0), min(v1 + 1, H), max(u0 - 1, 0), min(u1 + 1, W)
            zc = np.where(np.isfinite(Z[a0:a1, b0:b1]), Z[a0:a1, b0:b1], 10.0).astype(np.float32) * 1000.0
            farw, fdw, sdw = _far_neighbour(zc)
            wy, wx, wf, wd, wz = self._edges(zc, farw, fdw, sdw, a0, b0)
            inside = (wy >= v0) & (wy < v1) & (wx >= u0) & (wx < u1)
            ey = np.concatenate([ey[out], wy[inside]])
            ex = np.concatenate([ex[out], wx[inside]])
            far = np.concatenate([far[out], wf[inside]])
            fdir = np.concatenate([fdir[out], wd[inside]])
            zfg = np.concatenate([zfg[out], wz[inside]])
        n_e = len(ey)
        if n_e and (p.lateral_noise or p.flying_pixels or p.edge_filter):
            uf = self.bank.uniform_field()
            u = uf[:n_e]
            u2 = uf[n_e:2 * n_e] if 2 * n_e <= uf.size else uf[:n_e][::-1]
            moved = np.zeros(n_e, bool)
            if p.lateral_noise:
                from scipy.special import erfc

                sig_px = p.lateral_sigma_mm * self.fx / zfg
                moved = u < erfc(0.5 / (np.maximum(sig_px, 1e-6) * np.sqrt(2.0)))
                jy, jx = ey[moved], ex[moved]
                ny = np.clip(jy + _DY[fdir[moved]], 0, H - 1)
                nx = np.clip(jx + _DX[fdir[moved]], 0, W - 1)
                depth[jy, jx] = depth[ny, nx]
                ir[jy, jx] = ir[ny, nx]
                valid[jy, jx] = valid[ny, nx]
            if p.flying_pixels or p.edge_filter:
                fly = (~moved) & (u2 < p.flying_prob)
                fy, fx = ey[fly], ex[fly]
                if p.edge_filter:
                    valid[fy, fx] = False
                else:
                    depth[fy, fx] += u[fly] * (far[fly] - zfg[fly])
        # Markers / distractors: saturation, halo, zero depth in the disc and a ring.
        for fp in spheres:
            if fp.visible_fraction <= 0:
                continue
            v0, v1, u0, u1 = fp.window
            cov = fp.coverage
            sub_ir = ir[v0:v1, u0:u1]
            outside = fp.rho_px > fp.radius_px
            halo = (p.halo_amplitude * SATURATED * fp.visible_fraction) * np.exp(
                -np.maximum(fp.rho_px - fp.radius_px, 0.0) / p.halo_width_px) * outside
            val = sub_ir + cov * (p.marker_gain * SATURATED) + halo
            if p.hollow_markers and fp.radius_px >= p.hollow_min_radius_px:
                core = (fp.rho_px < p.hollow_core_fraction * fp.radius_px) & (cov > 0.99)
                val = np.where(core, p.hollow_core_counts + sub_ir, val)
            ir[v0:v1, u0:u1] = val
            ring = (cov > 0) | (fp.rho_px <= fp.radius_px + p.ring_px)
            valid[v0:v1, u0:u1] &= ~ring
        valid &= depth > MIN_DEPTH_MM
        valid &= depth <= MAX_DEPTH_MM
        depth += 0.5
        depth *= valid
        d16 = np.empty((H, W), np.uint16) if out_depth is None else out_depth
        np.copyto(d16, depth, casting="unsafe")
        np.clip(ir, 0, SATURATED, out=ir)
        ir += 0.5
        i16 = np.empty((H, W), np.uint16) if out_ir is None else out_ir
        np.copyto(i16, np.minimum(ir, SATURATED, out=ir), casting="unsafe")
        return d16, i16
