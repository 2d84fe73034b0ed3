"""Zeni et al. 2008 coordinate-based gait events (ablation alternative)."""

from __future__ import annotations

from typing import ClassVar

from kinegait.stages.common.events import EDGE_GUARD_FRAMES, as_events, bracketed, make, peak_times
from kinegait.stages.common.gaitprep import SagittalTrial, prepare
from kinegait.stages.common.sagittal import fill_short_nans
from pydantic import Field

from kinegait.artifacts import Artifact, GaitEvents, Markers
from kinegait.stage import AnalyzeStage, Port, StageConfig, StageContext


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
        # the data's runs as peak_times sees them (short gaps bridged)
        bridge = max(1, round(0.05 * trial.rate_hz))
        out += make(side, "heel_strike", bracketed(hs, t, fill_short_nans(hs_sig, bridge), guard_s))
        out += make(side, "toe_off", bracketed(to, t, fill_short_nans(to_sig, bridge), guard_s))
    return sorted(out, key=lambda e: e["time_s"])


class ZeniEvents(AnalyzeStage):
    """Gait events by Zeni 2008: extrema of heel/toe position relative to the hip marker."""

    name = "events-zeni"
    version = "2"
    outputs: ClassVar = {"events": Port(GaitEvents, "heel strikes and toe offs")}

    class Config(StageConfig):
        rate_hz: float = Field(100.0, gt=0, description="resampling rate before detection, Hz")
        prominence_m: float = Field(0.05, ge=0, description="minimum prominence of an extremum, m")
        min_distance_s: float = Field(0.4, ge=0, description="minimum time between events of one kind and side, s")
        subframe: bool = Field(True, description="locate extrema below sample resolution (parabola fit)")
        edge_guard_frames: float = Field(
            EDGE_GUARD_FRAMES, ge=0.0,
            description="extrema closer than this to the first / last sample of their signal's data (the "
                        "recording's edges or a gap) are not bracketed by data and refused; 0 = version 1, frames")

    config: Config  # what Stage.__init__ stores (typed StageConfig there)

    def run(self, ctx: StageContext, **inputs: Artifact) -> dict[str, Artifact]:
        m: Markers = inputs["markers"]  # type: ignore[assignment]
        c = self.config
        tr = prepare(m, c.rate_hz)
        return {"events": as_events(zeni_events(tr, c.prominence_m, c.min_distance_s, c.subframe, c.edge_guard_frames), self.name)}
