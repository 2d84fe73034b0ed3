"""The gait-event detectors' family (analyze plugins ``events-*``) and the helpers they share.

Every detector is a plain function ``detect(trial: SagittalTrial, **params) -> list[dict]``
returning ``{side, kind, time_s}`` dicts (seconds from the first frame), sorted by time, and a
thin plugin over it: a subclass of :class:`EventDetector` (one base class per algorithm family,
as gaitmap has) whose ``Config`` extends :class:`EventConfig` and whose ``detect`` method calls
the function with its parameters. The base class owns the ports, the resampling to
``Config.rate_hz`` and the conversion to :class:`~kinegait.artifacts.GaitEvents`, so every
detector takes and gives the same things and a contract test can run them all alike.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from kinegait.stages.common.gaitprep import SagittalTrial, prepare
from kinegait.stages.common.sagittal import fill_short_nans, index_to_time, parabolic_vertex, runs
from pydantic import Field
from scipy.signal import find_peaks

from kinegait.artifacts import Artifact, GaitEvent, GaitEvents, Markers
from kinegait.stage import AnalyzeStage, Port, StageConfig, StageContext


def peak_times(time_s: np.ndarray, y: np.ndarray, prominence: float, min_distance_s: float,
               rate_hz: float, refine: bool = True) -> list[float]:
    """Times of the local maxima of ``y`` (scipy find_peaks), refined by a 3-point parabola.

    Short NaN runs (<= 50 ms) are bridged linearly first; peaks touching remaining NaN are dropped.
    """
    yy = fill_short_nans(y, max(1, round(0.05 * rate_hz)))
    ok = np.isfinite(yy)
    if ok.sum() < 3:
        return []
    z = np.where(ok, yy, np.nanmin(yy[ok]) - 1e3)
    idx, _ = find_peaks(z, prominence=prominence, distance=max(1, round(min_distance_s * rate_hz)))
    out = []
    for i in idx:
        if not (ok[i - 1] and ok[i + 1]):
            continue
        x = parabolic_vertex(yy, int(i)) if refine else float(i)
        out.append(index_to_time(time_s, x))
    return out


#: Default edge guard of the detectors, in the recording's frames (see ``bracketed``).
EDGE_GUARD_FRAMES = 1.5


def bracketed(times: list[float], time_s: np.ndarray, y: np.ndarray, before_s: float,
              after_s: float | None = None) -> list[float]:
    """The event ``times`` (s) with at least ``before_s`` of finite samples of the signal ``y``
    they were located on (sampled at ``time_s``) before them and ``after_s`` (default
    ``before_s``) after them, within one run of data.

    An event within the guard of the first / last sample of the data, or of a gap, is not
    bracketed by data: the recording (or the marker) starts or stops there, so the extremum or
    threshold crossing found there may be the edge itself or the spline's end effect (a heel
    strike "found" 20 ms into a recording that starts in mid-stance), and its time cannot be
    located. Both guards 0 keep every event (the detectors' earlier versions).
    """
    after_s = before_s if after_s is None else after_s
    if (before_s <= 0 and after_s <= 0) or not times:
        return list(times)
    spans = [(float(time_s[a]), float(time_s[b - 1])) for a, b in runs(np.isfinite(y))]
    eps = 1e-9
    return [t for t in times if any(t0 + before_s - eps <= t <= t1 - after_s + eps for t0, t1 in spans)]


def as_events(items: list[dict], method: str) -> GaitEvents:
    items = sorted(items, key=lambda e: e["time_s"])
    return GaitEvents(events=[GaitEvent(side=e["side"], kind=e["kind"], time_s=float(e["time_s"])) for e in items],
                      method=method)


def make(side: str, kind: str, times: list[float]) -> list[dict]:
    return [{"side": side, "kind": kind, "time_s": float(t)} for t in times]


def bracketed_extrema(side: str, hs: list[float], to: list[float], time_s: np.ndarray, hs_signal: np.ndarray,
                      to_signal: np.ndarray, guard_s: float, rate_hz: float) -> list[dict]:
    """One side's heel strikes ``hs`` and toe offs ``to`` (s), found by :func:`peak_times` on
    ``hs_signal`` / ``to_signal``, that are :func:`bracketed` by ``guard_s`` of data as
    :func:`peak_times` saw it (gaps up to 50 ms bridged)."""
    bridge = max(1, round(0.05 * rate_hz))
    return (make(side, "heel_strike", bracketed(hs, time_s, fill_short_nans(hs_signal, bridge), guard_s))
            + make(side, "toe_off", bracketed(to, time_s, fill_short_nans(to_signal, bridge), guard_s)))


class EventConfig(StageConfig):
    """The parameters every gait-event detector has."""

    rate_hz: float = Field(100.0, gt=0, description="resampling rate before detection, Hz")
    subframe: bool = Field(True, description="locate extrema below sample resolution (parabola fit)")
    edge_guard_frames: float = Field(
        EDGE_GUARD_FRAMES, ge=0.0,
        description="extrema closer than this to the first / last sample of their signal's data (the "
                    "recording's edges or a gap) are not bracketed by data and refused; 0 = version 1, frames")


class EventDetector(AnalyzeStage):
    """Base of the gait-event detectors: labelled (filled) markers in, ``events`` out.

    ``run`` resamples the sagittal trajectories to ``Config.rate_hz`` (``gaitprep.prepare``, on
    the recording's timestamps) and hands them to :meth:`detect`, which a detector implements by
    calling its plain function with its config; times are seconds from the first frame.
    """

    outputs: ClassVar = {"events": Port(GaitEvents, "heel strikes and toe offs")}
    Config: ClassVar[type[EventConfig]] = EventConfig
    config: EventConfig  # what Stage.__init__ stores (a subclass narrows it to its own Config)

    def detect(self, trial: SagittalTrial) -> list[dict]:
        """``{side, kind, time_s}`` events of ``trial`` (resampled to ``self.config.rate_hz``)."""
        raise NotImplementedError

    def run(self, ctx: StageContext, **inputs: Artifact) -> dict[str, Artifact]:
        m: Markers = inputs["markers"]  # type: ignore[assignment]
        return {"events": as_events(self.detect(prepare(m, self.config.rate_hz)), self.name)}


def clean_alternation(events: list[dict], min_separation_s: float = 0.1) -> list[dict]:
    """Per side, keep events that alternate HS, TO, HS ...; of two same-kind events in a row
    the later HS / earlier TO is dropped only when closer than ``min_separation_s`` (duplicates)."""
    out: list[dict] = []
    for side in ("L", "R"):
        seq = sorted((e for e in events if e["side"] == side), key=lambda e: e["time_s"])
        kept: list[dict] = []
        for e in seq:
            if kept and kept[-1]["kind"] == e["kind"] and e["time_s"] - kept[-1]["time_s"] < min_separation_s:
                continue
            kept.append(e)
        out.extend(kept)
    return sorted(out, key=lambda e: e["time_s"])
