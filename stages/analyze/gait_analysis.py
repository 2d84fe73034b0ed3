"""The default analysis node: events by a chosen detector, then spatio-temporal parameters (II-D)."""

from __future__ import annotations

from typing import Literal, Protocol

from kinegait.stages.analyze.events_desailly import desailly_events
from kinegait.stages.analyze.events_gradient import gradient_events
from kinegait.stages.analyze.events_oconnor import oconnor_events
from kinegait.stages.analyze.events_zeni import zeni_events
from kinegait.stages.analyze.spatiotemporal import SpatioTemporal, SpatioTemporalConfig, gait_result
from kinegait.stages.common.events import EDGE_GUARD_FRAMES
from kinegait.stages.common.gaitprep import SagittalTrial, prepare
from pydantic import Field

from kinegait.artifacts import Artifact, Markers
from kinegait.stage import AnalyzeStage, StageContext

EventMethod = Literal["gradient", "zeni", "desailly", "oconnor"]


class EventFunction(Protocol):
    """What the detectors share: a trial in, event dicts out (their own parameters keep defaults)."""

    def __call__(self, trial: SagittalTrial, *, edge_guard_frames: float = ...) -> list[dict]: ...


def detect_events(markers: Markers, method: EventMethod, rate_hz: float = 100.0,
                  gradient_version: Literal["3", "2"] = "3",
                  edge_guard_frames: float = EDGE_GUARD_FRAMES) -> list[dict]:
    """Events of ``markers`` by ``method`` with each detector's default parameters
    (``gradient_version = "2"``: the gradient method without its version-3 additions), refusing
    events within ``edge_guard_frames`` of the recording's frames from the data's edges (0: off)."""
    tr = prepare(markers, rate_hz)
    if method == "gradient" and gradient_version == "2":
        return gradient_events(tr, hs_ankle_threshold_ratio=None, edge_guard_frames=edge_guard_frames)
    detectors: dict[str, EventFunction] = {"gradient": gradient_events, "zeni": zeni_events,
                                           "desailly": desailly_events, "oconnor": oconnor_events}
    return detectors[method](tr, edge_guard_frames=edge_guard_frames)


class GaitAnalysisConfig(SpatioTemporalConfig):
    event_method: EventMethod = Field(
        "gradient", description="event detector: the paper's global gradient method, zeni, desailly or oconnor")
    gradient_version: Literal["3", "2"] = Field(
        "3", description="defaults of the events-gradient version used when event_method is gradient (2: the heel "
                         "threshold also when the ankle stands in for the heel; gait-analysis version 1) (choice)")
    edge_guard_frames: float = Field(
        EDGE_GUARD_FRAMES, ge=0.0,
        description="events closer than this to the first / last sample of their trajectory's data are not "
                    "bracketed by data and refused (the detectors' edge_guard_frames); 0 = version 2, frames")


class GaitAnalysis(AnalyzeStage):
    """Gait events, knee angle, steps/strides, stance/swing and symmetry from marker trajectories."""

    name = "gait-analysis"
    version = "8"  # 4: spatiotemporal 2's inter-ASIS distance (hip_marker 'asis': >= 10 frames, 0.15-0.40 m);
    # 5: spatiotemporal 3's null SD of a single value (was 0.0); 6: spatiotemporal 4's quality wording;
    # 7: spatiotemporal 5's knee peak flexion only from a stride whose swing has the knee angle throughout;
    # 8: spatiotemporal 6's: or whose largest value lies in the swing between known samples
    Config = GaitAnalysisConfig

    @classmethod
    def contract_inputs(cls, n_frames: int) -> dict[str, Artifact] | None:
        got = SpatioTemporal.contract_inputs(n_frames)
        return {"markers": got["markers"]} if got else None

    def run(self, ctx: StageContext, **inputs: Artifact) -> dict[str, Artifact]:
        m: Markers = inputs["markers"]  # type: ignore[assignment]
        c: GaitAnalysisConfig = self.config  # type: ignore[assignment]
        events = detect_events(m, c.event_method, c.rate_hz, c.gradient_version, c.edge_guard_frames)
        prov = {"analyze": self.name, "version": self.version, "events_method": c.event_method,
                "config": c.model_dump(mode="json")}
        return {"gait": gait_result(ctx, m, events, c, prov)}
