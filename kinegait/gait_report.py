"""The gait report document (``gait.json``), the exchange format between analysis, the local
report folder and the tele-rehabilitation server. ``data_schema/gait_report.schema.json`` is
generated from these models.

Times are seconds from the recording's first frame timestamp; lengths metres; angles degrees
(knee: 0 = straight leg, flexion positive). ``side`` of a step is the leading foot.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

REPORT_VERSION = 1

Side = Literal["L", "R"]


class _M(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Event(_M):
    side: Side
    kind: Literal["heel_strike", "toe_off"]
    time_s: float


class Step(_M):
    side: Side = Field(description="leading foot")
    start_s: float
    end_s: float
    length_m: float | None = None
    duration_s: float | None = Field(None, description="end_s - start_s, s")
    length_hs_m: float | None = Field(None, description="alternative: heel distance at the leading heel strike, m")


class Stride(_M):
    side: Side
    start_s: float
    end_s: float
    length_m: float | None = None
    duration_s: float
    stance_s: float | None = None
    swing_s: float | None = None
    stance_pct: float | None = None
    swing_pct: float | None = None
    length_hs_m: float | None = Field(None, description="alternative: heel displacement between heel strikes, m")
    double_support_s: float | None = Field(None, description="initial + terminal double support, s")
    double_support_pct: float | None = Field(None, description="double support, % of the stride")
    phases_pct: dict[str, float] | None = Field(
        None, description="start of each gait phase (initial_contact, loading_response, mid_stance, terminal_stance, "
        "pre_swing, initial_swing, mid_swing, terminal_swing), % of the stride")
    knee_peak_flexion_deg: float | None = Field(None, description="maximum knee flexion in the stride, degrees")


class CycleCurve(_M):
    """A curve normalised to the gait cycle: 101 samples at 0, 1, ..., 100 %."""

    n: int = 0
    mean: list[float | None] = Field(default_factory=list, description="degrees, null where unknown")
    sd: list[float | None] = Field(default_factory=list, description="degrees, null where unknown")


class KneeAngle(_M):
    time_s: list[float] = Field(default_factory=list)
    L: list[float | None] = Field(default_factory=list, description="degrees, null where unknown")
    R: list[float | None] = Field(default_factory=list, description="degrees, null where unknown")


class Stat(_M):
    mean: float | None = None
    sd: float | None = None
    n: int = 0


class Summary(_M):
    """Means and SDs; ``per_side`` maps a measure name to {L: Stat, R: Stat}."""

    model_config = ConfigDict(extra="allow")
    cadence_steps_per_min: float | None = None
    speed_m_per_s: float | None = None
    step_length_m: Stat = Stat()
    stride_length_m: Stat = Stat()
    stride_time_s: Stat = Stat()
    stance_pct: Stat = Stat()
    swing_pct: Stat = Stat()
    double_support_pct: Stat = Stat()
    per_side: dict[str, dict[str, Stat]] = Field(default_factory=dict)
    symmetry_index_pct: dict[str, float | None] = Field(
        default_factory=dict, description="SI = (R - L) / (0.5 (R + L)) x 100 per measure (Robinson 1987)"
    )


class ExcludedStride(_M):
    side: Side
    start_s: float
    reason: str


class Quality(_M):
    model_config = ConfigDict(extra="allow")
    markers_found: dict[str, float] = Field(default_factory=dict, description="fraction of frames per marker")
    filled_fraction: float = 0.0
    excluded_strides: list[ExcludedStride] = Field(default_factory=list)
    notes: list[str] = Field(default_factory=list)


class GaitReport(_M):
    """One trial's gait report."""

    model_config = ConfigDict(extra="allow")
    report_version: int = REPORT_VERSION
    trial: str
    subject: str
    manifest: dict[str, str] = Field(default_factory=dict)
    events: list[Event] = Field(default_factory=list)
    steps: list[Step] = Field(default_factory=list)
    strides: list[Stride] = Field(default_factory=list)
    knee_angle: KneeAngle = KneeAngle()
    knee_cycle: dict[str, CycleCurve] = Field(
        default_factory=dict, description="knee angle over the normalised gait cycle per side (L, R): mean and SD")
    summary: Summary = Summary()
    quality: Quality = Quality()
    provenance: dict[str, Any] = Field(default_factory=dict, description="pipeline, plugins and versions")
