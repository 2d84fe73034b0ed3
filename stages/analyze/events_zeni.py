"""Zeni et al. 2008 coordinate-based gait events (ablation alternative)."""

from __future__ import annotations

from typing import ClassVar

from kinegait.stages.common.events import as_events, make, peak_times
from kinegait.stages.common.gaitprep import SagittalTrial, prepare
from pydantic import Field

from kinegait.artifacts import Artifact, GaitEvents, Markers
from kinegait.stage import AnalyzeStage, Port, StageConfig, StageContext


def zeni_events(trial: SagittalTrial, prominence_m: float = 0.05, min_distance_s: float = 0.4,
                refine: bool = True) -> list[dict]:
    """Zeni, Richards & Higginson 2008 (Gait Posture 27:710): HS = maxima of the heel's
    forward position relative to the pelvis (here the hip marker, the sagittal model's pelvis
    proxy), TO = minima of the toe's relative position. Extrema located with a 3-point parabola.
    The ankle replaces a missing heel; the heel replaces a missing toe.
    """
    pelvis = trial.pelvis_h()
    out: list[dict] = []
    for side in ("L", "R"):
        _, heel, _ = trial.first_available(side, ("HEE", "ANK"))
        _, toe, _ = trial.first_available(side, ("TOE", "HEE", "ANK"))
        out += make(side, "heel_strike", peak_times(trial.time_s, heel - pelvis, prominence_m, min_distance_s,
                                                     trial.rate_hz, refine))
        out += make(side, "toe_off", peak_times(trial.time_s, -(toe - pelvis), prominence_m, min_distance_s,
                                                 trial.rate_hz, refine))
    return sorted(out, key=lambda e: e["time_s"])


class ZeniEvents(AnalyzeStage):
    """Gait events by Zeni 2008: extrema of heel/toe position relative to the hip marker."""

    name = "events-zeni"
    version = "1"
    outputs: ClassVar = {"events": Port(GaitEvents, "heel strikes and toe offs")}

    class Config(StageConfig):
        rate_hz: float = Field(100.0, description="resampling rate before detection, Hz")
        prominence_m: float = Field(0.05, description="minimum prominence of an extremum, m")
        min_distance_s: float = Field(0.4, description="minimum time between events of one kind and side, s")
        subframe: bool = Field(True, description="locate extrema below sample resolution (parabola fit)")

    def run(self, ctx: StageContext, **inputs: Artifact) -> dict[str, Artifact]:
        m: Markers = inputs["markers"]  # type: ignore[assignment]
        c = self.config
        tr = prepare(m, c.rate_hz)
        return {"events": as_events(zeni_events(tr, c.prominence_m, c.min_distance_s, c.subframe), self.name)}
