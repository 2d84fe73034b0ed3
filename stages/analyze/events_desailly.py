"""Desailly et al. 2009 high-pass algorithm (HPA) gait events (ablation alternative)."""

from __future__ import annotations

import numpy as np
from kinegait.stages.common.events import (
    EDGE_GUARD_FRAMES,
    EventConfig,
    EventDetector,
    bracketed_extrema,
    peak_times,
)
from kinegait.stages.common.gaitprep import SagittalTrial
from kinegait.stages.common.sagittal import fill_short_nans, runs
from pydantic import Field
from scipy.signal import butter, sosfiltfilt


def stride_frequency_hz(h: np.ndarray, rate_hz: float, default_hz: float = 0.9) -> float:
    """Dominant stride frequency (0.4-2 Hz) of a heel's forward velocity, by FFT; ``default_hz``
    when the trial is too short to resolve it."""
    y = np.diff(h[np.isfinite(h)]) * rate_hz
    if y.size < rate_hz * 1.5:
        return default_hz
    y = y - y.mean()
    n = 1 << int(np.ceil(np.log2(y.size * 4)))
    spec = np.abs(np.fft.rfft(y * np.hanning(y.size), n))
    f = np.fft.rfftfreq(n, 1.0 / rate_hz)
    band = (f >= 0.4) & (f <= 2.0)
    return float(f[band][np.argmax(spec[band])]) if band.any() else default_hz


def highpass(y: np.ndarray, rate_hz: float, cutoff_hz: float, order: int = 4) -> np.ndarray:
    """Zero-lag Butterworth high-pass of each finite run of ``y`` (linear trend removed first)."""
    out = np.full(y.shape, np.nan)
    yy = fill_short_nans(y, int(0.1 * rate_hz))
    sos = butter(order, cutoff_hz / (0.5 * rate_hz), btype="highpass", output="sos")
    for a, b in runs(np.isfinite(yy)):
        seg = yy[a:b]
        if seg.size < 8:
            continue
        x = np.arange(seg.size)
        seg = seg - np.polyval(np.polyfit(x, seg, 1), x)
        out[a:b] = sosfiltfilt(sos, seg, padlen=min(seg.size - 1, 3 * (2 * len(sos) + 1)))
    return out


def desailly_events(trial: SagittalTrial, cutoff_ratio: float = 0.5, prominence_m: float = 0.03,
                    min_distance_s: float = 0.4, refine: bool = True,
                    edge_guard_frames: float = EDGE_GUARD_FRAMES) -> list[dict]:
    """Desailly et al. 2009 (Gait Posture 29:76): high-pass the forward heel and forefoot
    positions (cut-off = ``cutoff_ratio`` x stride frequency, which removes the progression
    trend); HS = maxima of the filtered heel, TO = minima of the filtered toe. Extrema closer
    than ``edge_guard_frames`` of the recording's frames to the edge of the data are refused
    (the filter's edge transients lie there too; ``stages.common.events.bracketed``; 0: version 1)."""
    guard_s = edge_guard_frames * trial.source_frame_s
    t = trial.time_s
    out: list[dict] = []
    for side in ("L", "R"):
        _, heel, _ = trial.first_available(side, ("HEE", "ANK"))
        _, toe, _ = trial.first_available(side, ("TOE", "HEE", "ANK"))
        fc = cutoff_ratio * stride_frequency_hz(heel, trial.rate_hz)
        hf = highpass(heel, trial.rate_hz, fc)
        tf = highpass(toe, trial.rate_hz, fc)
        hs = peak_times(t, hf, prominence_m, min_distance_s, trial.rate_hz, refine)
        to = peak_times(t, -tf, prominence_m, min_distance_s, trial.rate_hz, refine)
        out += bracketed_extrema(side, hs, to, t, hf, tf, guard_s, trial.rate_hz)
    return sorted(out, key=lambda e: e["time_s"])


class DesaillyEvents(EventDetector):
    """Gait events by Desailly 2009: extrema of high-pass filtered heel/toe forward position."""

    name = "events-desailly"
    version = "2"

    class Config(EventConfig):
        cutoff_ratio: float = Field(0.5, gt=0, description="high-pass cut-off as a fraction of the stride frequency (ratio)")
        prominence_m: float = Field(0.03, ge=0, description="minimum prominence of an extremum, m")
        min_distance_s: float = Field(0.4, ge=0, description="minimum time between events of one kind and side, s")

    config: Config  # what Stage.__init__ stores (typed StageConfig there)

    def detect(self, trial: SagittalTrial) -> list[dict]:
        c = self.config
        return desailly_events(trial, c.cutoff_ratio, c.prominence_m, c.min_distance_s, c.subframe, c.edge_guard_frames)
