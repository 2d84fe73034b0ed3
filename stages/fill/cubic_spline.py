"""Cubic-spline gap filling (ablation alternative)."""

from __future__ import annotations

from functools import partial

import numpy as np
from kinegait.stages.common.gaps import FillConfig, Gap, apply_fill
from pydantic import Field
from scipy.interpolate import CubicSpline

from kinegait.artifacts import Markers
from kinegait.stage import FillStage, StageContext


def spline_gap(t: np.ndarray, pos: np.ndarray, gap: Gap, context: int = 8) -> np.ndarray | None:
    """Positions (gap frames, 3) of a not-a-knot cubic spline through up to ``context`` valid
    samples on each side of the gap (only the contiguous valid samples next to the gap)."""
    j = gap.marker
    ok = np.all(np.isfinite(pos[:, j]), axis=1)
    before: list[int] = []
    i = gap.start - 1
    while i >= 0 and ok[i] and len(before) < context:
        before.append(i)
        i -= 1
    after: list[int] = []
    i = gap.stop
    while i < len(t) and ok[i] and len(after) < context:
        after.append(i)
        i += 1
    idx = np.array(before[::-1] + after)
    if idx.size < 2:
        return None
    if idx.size < 4:
        u = ((t[gap.start:gap.stop] - t[idx[0]]) / (t[idx[-1]] - t[idx[0]]))[:, None]
        return (1 - u) * pos[idx[0], j] + u * pos[idx[-1], j]
    return CubicSpline(t[idx], pos[idx, j], axis=0)(t[gap.start:gap.stop])


class CubicSplineFill(FillStage):
    """Not-a-knot cubic spline through the samples around each gap (ablation); long gaps stay gaps."""

    name = "cubic-spline"
    version = "1"

    class Config(FillConfig):
        context_samples: int = Field(8, ge=2, description="valid samples used on each side of a gap, samples")

    config: Config  # what Stage.__init__ stores (typed StageConfig there)

    def fill(self, ctx: StageContext, markers: Markers) -> Markers:
        return apply_fill(markers, partial(spline_gap, context=self.config.context_samples), self.config.max_gap_s,
                          self.config.min_confidence)
