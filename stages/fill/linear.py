"""Linear gap filling (ablation baseline)."""

from __future__ import annotations

import numpy as np
from kinegait.stages.common.gaps import FillConfig, Gap, apply_fill

from kinegait.artifacts import Markers
from kinegait.stage import FillStage, StageContext


def linear_gap(t: np.ndarray, pos: np.ndarray, gap: Gap) -> np.ndarray:
    """Positions (gap frames, 3) on the straight line between the two bracketing valid samples."""
    a, b, j = gap.start - 1, gap.stop, gap.marker
    u = ((t[gap.start:gap.stop] - t[a]) / (t[b] - t[a]))[:, None]
    return (1.0 - u) * pos[a, j] + u * pos[b, j]


class LinearFill(FillStage):
    """Linear interpolation across gaps (ablation baseline); long gaps stay gaps."""

    name = "linear"
    version = "1"

    class Config(FillConfig):
        """``max_gap_s`` and ``min_confidence`` (:class:`~kinegait.stages.common.gaps.FillConfig`)."""

    config: Config  # what Stage.__init__ stores (typed StageConfig there)

    def fill(self, ctx: StageContext, markers: Markers) -> Markers:
        return apply_fill(markers, linear_gap, self.config.max_gap_s, self.config.min_confidence)
