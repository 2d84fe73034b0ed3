"""Gap bookkeeping shared by the fill plugins.

A *gap* of a marker is a run of frames where its position is NaN. Its duration is the time
between the last valid sample before and the first valid sample after it (``markers.time_s``;
dropped frames lengthen a gap because they are real time). Gaps at the start or end of the
trial have no sample on one side and are never filled.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from kinegait.stages.common.sagittal import runs
from pydantic import Field

from kinegait.artifacts import Markers
from kinegait.stage import StageConfig


@dataclass(frozen=True)
class Gap:
    marker: int
    start: int  # first missing frame
    stop: int  # one past the last missing frame
    duration_s: float  # time between the bracketing valid samples; inf at the trial's edges

    @property
    def interior(self) -> bool:
        return np.isfinite(self.duration_s)


def find_gaps(time_s: np.ndarray, position_m: np.ndarray) -> list[Gap]:
    """All gaps of every marker, in marker then time order."""
    t = np.asarray(time_s, dtype=np.float64)
    pos = np.asarray(position_m)
    n = pos.shape[0]
    out: list[Gap] = []
    for j in range(pos.shape[1]):
        ok = np.all(np.isfinite(pos[:, j]), axis=1)
        if not ok.any():
            out.append(Gap(j, 0, n, float("inf")))
            continue
        for a, b in runs(~ok):
            dur = float(t[b] - t[a - 1]) if a > 0 and b < n else float("inf")
            out.append(Gap(j, a, b, dur))
    return out


#: A kernel fills one interior gap of one marker: (time_s, position (T, M, 3) working copy,
#: gap) -> (stop - start, 3) positions, or None when it cannot fill this gap.
Kernel = Callable[[np.ndarray, np.ndarray, Gap], "np.ndarray | None"]


class FillConfig(StageConfig):
    """The settings every fill plugin shares."""

    max_gap_s: float = Field(0.3, gt=0.0, description="longest gap that is filled (time between the bracketing samples), s")
    min_confidence: float = Field(0.0, ge=0.0, le=1.0,
                                  description="labelled samples with a lower identification confidence are "
                                              "treated as gaps and filled like them (0 = keep every sample), ratio")


def drop_unconfident(position_m: np.ndarray, confidence: np.ndarray, min_confidence: float) -> np.ndarray:
    """A copy of ``position_m`` (T, M, 3) with the samples whose ``confidence`` (T, M) is below
    ``min_confidence`` set to NaN. A label the identifier doubts (a blob of the other foot or a
    half-occluded marker, typically for a frame or two) makes a worse sample than the filled curve
    across it; one wrong heel position is enough to move a heel strike by 100 ms or more."""
    pos = np.array(position_m, dtype=np.float64, copy=True)
    if min_confidence > 0.0:
        pos[np.asarray(confidence) < min_confidence] = np.nan
    return pos


def apply_fill(markers: Markers, kernel: Kernel, max_gap_s: float, min_confidence: float = 0.0) -> Markers:
    """Fill every interior gap not longer than ``max_gap_s`` with ``kernel``.

    Samples less confident than ``min_confidence`` are removed first (:func:`drop_unconfident`)
    and become part of the gaps. Returns new Markers: filled samples flagged in ``filled``
    (existing flags kept), every gap left open listed in ``gaps`` as ``{marker, start_s, end_s,
    duration_s, reason}``.
    """
    t = np.asarray(markers.time_s, dtype=np.float64)
    pos = drop_unconfident(markers.position_m, markers.confidence, min_confidence)
    filled = np.array(markers.filled, dtype=bool, copy=True)
    open_gaps: list[dict] = []
    for g in find_gaps(t, pos):
        name = markers.labels[g.marker]
        start_s = float(t[g.start]) if len(t) else 0.0
        end_s = float(t[g.stop - 1]) if len(t) else 0.0
        if not g.interior:
            reason = "never found" if g.start == 0 and g.stop == len(t) else "at the trial's start or end"
        elif g.duration_s > max_gap_s + 1e-9:
            reason = f"longer than max_gap_s={max_gap_s:g} s"
        else:
            vals = kernel(t, pos, g)
            if vals is not None and np.all(np.isfinite(vals)):
                pos[g.start:g.stop, g.marker] = vals
                filled[g.start:g.stop, g.marker] = True
                continue
            reason = "not enough neighbouring data"
        open_gaps.append({"marker": name, "start_s": start_s, "end_s": end_s,
                          "duration_s": None if not np.isfinite(g.duration_s) else round(g.duration_s, 6),
                          "reason": reason})
    out = markers.replace(position_m=pos, filled=filled, gaps=open_gaps)
    assert isinstance(out, Markers)  # replace() keeps the type; the core annotates it as Artifact
    return out


def neighbour_slope(t: np.ndarray, y: np.ndarray, i: int, step: int) -> np.ndarray | None:
    """One-sided difference quotient at valid sample ``i`` towards ``i + step`` (step = -1 or +1)."""
    j = i + step
    if j < 0 or j >= len(t) or not np.all(np.isfinite(y[j])):
        return None
    return (y[i] - y[j]) / (t[i] - t[j])


def neighbour_tangent(t: np.ndarray, y: np.ndarray, i: int, step: int) -> np.ndarray | None:
    """Tangent at valid sample ``i`` from the samples on the side away from the gap.

    Second-order one-sided difference (derivative at ``i`` of the parabola through ``i``,
    ``i + step``, ``i + 2 step``) when both neighbours are valid, else the first-order quotient.
    """
    j, k = i + step, i + 2 * step
    if j < 0 or j >= len(t) or not np.all(np.isfinite(y[j])):
        return None
    if k < 0 or k >= len(t) or not np.all(np.isfinite(y[k])):
        return (y[i] - y[j]) / (t[i] - t[j])
    # Lagrange derivative at t_i through (t_i, t_j, t_k), valid for uneven spacing
    ti, tj, tk = t[i], t[j], t[k]
    return (y[i] * (2 * ti - tj - tk) / ((ti - tj) * (ti - tk)) + y[j] * (ti - tk) / ((tj - ti) * (tj - tk))
            + y[k] * (ti - tj) / ((tk - ti) * (tk - tj)))
