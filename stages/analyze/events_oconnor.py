"""O'Connor et al. 2007 foot-velocity algorithm (FVA) gait events (ablation alternative)."""

from __future__ import annotations

import numpy as np
from kinegait.stages.common.events import EDGE_GUARD_FRAMES, EventConfig, EventDetector, bracketed, make
from kinegait.stages.common.gaitprep import SagittalTrial
from kinegait.stages.common.sagittal import fill_short_nans, index_to_time, parabolic_vertex, runs
from pydantic import Field
from scipy.signal import butter, find_peaks, sosfiltfilt


def lowpass(y: np.ndarray, rate_hz: float, cutoff_hz: float, order: int = 4) -> np.ndarray:
    """Zero-lag Butterworth low-pass of each finite run of ``y``."""
    out = np.full(y.shape, np.nan)
    if cutoff_hz >= 0.5 * rate_hz:
        return y.copy()
    sos = butter(order, cutoff_hz / (0.5 * rate_hz), output="sos")
    for a, b in runs(np.isfinite(y)):
        if b - a < 8:
            continue
        out[a:b] = sosfiltfilt(sos, y[a:b], padlen=min(b - a - 1, 3 * (2 * len(sos) + 1)))
    return out


def oconnor_events(trial: SagittalTrial, cutoff_hz: float = 7.0, window_s: float = 0.5,
                   refine: bool = True, edge_guard_frames: float = EDGE_GUARD_FRAMES) -> list[dict]:
    """O'Connor et al. 2007 (Gait Posture 25:469): foot centre = (heel + toe) / 2; mid-swing =
    peaks of its forward velocity (> 30 % of the range, >= 0.25 s apart); HS = first local
    minimum of its vertical velocity within ``window_s`` after a mid-swing peak; TO = last
    local maximum of the vertical velocity within ``window_s`` before it. The peak search sees
    missing data as -inf, so the first / last sample of a run could be taken for an extremum:
    events closer than ``edge_guard_frames`` of the recording's frames to the edge of the data
    are refused (``stages.common.events.bracketed``; 0: version 1)."""
    guard_s = edge_guard_frames * trial.source_frame_s
    rate = trial.rate_hz
    t = trial.time_s
    out: list[dict] = []
    for side in ("L", "R"):
        _, hh, hv = trial.first_available(side, ("HEE", "ANK"))
        _, th, tv = trial.first_available(side, ("TOE", "HEE", "ANK"))
        ch = lowpass(fill_short_nans((hh + th) / 2, int(0.1 * rate)), rate, cutoff_hz)
        cv = lowpass(fill_short_nans((hv + tv) / 2, int(0.1 * rate)), rate, cutoff_hz)
        if np.isfinite(ch).sum() < 10:
            continue
        vx = np.gradient(ch) * rate
        vz = np.gradient(cv) * rate
        okx = np.isfinite(vx)
        rng = float(np.nanmax(vx) - np.nanmin(vx))
        px, _ = find_peaks(np.where(okx, vx, -np.inf), prominence=0.3 * rng, distance=max(1, int(0.25 * rate)))
        okz = np.isfinite(vz)
        rz = float(np.nanmax(vz) - np.nanmin(vz)) if okz.any() else 0.0
        zmin, _ = find_peaks(np.where(okz, -vz, -np.inf), prominence=0.05 * rz)
        zmax, _ = find_peaks(np.where(okz, vz, -np.inf), prominence=0.05 * rz)
        w = int(window_s * rate)
        hs, to = [], []
        for p in px:
            after = zmin[(zmin > p) & (zmin <= p + w)]
            if after.size:
                i = int(after[0])
                hs.append(index_to_time(t, parabolic_vertex(-vz, i) if refine else i))
            before = zmax[(zmax < p) & (zmax >= p - w)]
            if before.size:
                i = int(before[-1])
                to.append(index_to_time(t, parabolic_vertex(vz, i) if refine else i))
        out += make(side, "heel_strike", bracketed(hs, t, vz, guard_s))
        out += make(side, "toe_off", bracketed(to, t, vz, guard_s))
    return sorted(out, key=lambda e: e["time_s"])


class OConnorEvents(EventDetector):
    """Gait events by O'Connor 2007: foot-centre vertical velocity around mid-swing peaks."""

    name = "events-oconnor"
    version = "2"

    class Config(EventConfig):
        cutoff_hz: float = Field(7.0, gt=0, description="low-pass cut-off of the foot trajectories, Hz")
        window_s: float = Field(0.5, gt=0, description="search window around each mid-swing peak, s")
        edge_guard_frames: float = Field(
            EDGE_GUARD_FRAMES, ge=0.0,
            description="events closer than this to the first / last sample of the foot's data (the "
                        "recording's edges or a gap) are not bracketed by data and refused; 0 = version 1, frames")

    config: Config  # what Stage.__init__ stores (typed StageConfig there)

    def detect(self, trial: SagittalTrial) -> list[dict]:
        c = self.config
        return oconnor_events(trial, c.cutoff_hz, c.window_s, c.subframe, c.edge_guard_frames)
