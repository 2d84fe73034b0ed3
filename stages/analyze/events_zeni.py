"""Zeni et al. 2008 coordinate-based gait events (ablation alternative)."""

from __future__ import annotations

from kinegait.stages.common.events import (
    EDGE_GUARD_FRAMES,
    EventConfig,
    EventDetector,
    bracketed_extrema,
    peak_times,
)
from kinegait.stages.common.gaitprep import SagittalTrial
from pydantic import Field


def zeni_events(trial: SagittalTrial, prominence_m: float = 0.05, min_distance_s: float = 0.4,
                refine: bool = True, edge_guard_frames: float = EDGE_GUARD_FRAMES) -> list[dict]:
    """Zeni, Richards & Higginson 2008 (Gait Posture 27:710): HS = maxima of the heel's
    forward position relative to the pelvis (here the hip marker, the sagittal model's pelvis
    proxy), TO = minima of the toe's relative position. Extrema located with a 3-point parabola.
    The ankle replaces a missing heel; the heel replaces a missing toe. Extrema closer than
    ``edge_guard_frames`` of the recording's frames to the edge of the data are refused
    (``stages.common.events.bracketed``; 0: version 1).
    """
    pelvis = trial.pelvis_h()
    guard_s = edge_guard_frames * trial.source_frame_s
    t = trial.time_s
    out: list[dict] = []
    for side in ("L", "R"):
        _, heel, _ = trial.first_available(side, ("HEE", "ANK"))
        _, toe, _ = trial.first_available(side, ("TOE", "HEE", "ANK"))
        hs_sig, to_sig = heel - pelvis, -(toe - pelvis)
        hs = peak_times(t, hs_sig, prominence_m, min_distance_s, trial.rate_hz, refine)
        to = peak_times(t, to_sig, prominence_m, min_distance_s, trial.rate_hz, refine)
        out += bracketed_extrema(side, hs, to, t, hs_sig, to_sig, guard_s, trial.rate_hz)
    return sorted(out, key=lambda e: e["time_s"])


class ZeniEvents(EventDetector):
    """Gait events by Zeni 2008: extrema of heel/toe position relative to the hip marker."""

    name = "events-zeni"
    version = "2"

    class Config(EventConfig):
        prominence_m: float = Field(0.05, ge=0, description="minimum prominence of an extremum, m")
        min_distance_s: float = Field(0.4, ge=0, description="minimum time between events of one kind and side, s")

    config: Config  # what Stage.__init__ stores (typed StageConfig there)

    def detect(self, trial: SagittalTrial) -> list[dict]:
        c = self.config
        return zeni_events(trial, c.prominence_m, c.min_distance_s, c.subframe, c.edge_guard_frames)
