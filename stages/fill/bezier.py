"""Cubic Bezier gap filling (the paper's method, Section II-C)."""

from __future__ import annotations

import numpy as np
from kinegait.stages.common.gaps import FillConfig, Gap, apply_fill, neighbour_tangent

from kinegait.artifacts import Markers
from kinegait.stage import FillStage, StageContext


def bezier_gap(t: np.ndarray, pos: np.ndarray, gap: Gap) -> np.ndarray:
    """Positions (gap frames, 3) of a cubic Bezier curve bridging one interior gap.

    End points P0 = x(t_a), P3 = x(t_b) are the valid samples bracketing the gap; the control
    points follow the neighbouring samples' tangents m_a, m_b (second-order one-sided differences
    of the two samples outside the gap, the chord slope when no neighbour is valid):
    P1 = P0 + m_a T / 3, P2 = P3 - m_b T / 3, T = t_b - t_a. The curve parameter is
    u = (t - t_a) / T, so the curve equals the cubic Hermite interpolant of (x, m) at both ends.
    """
    a, b, j = gap.start - 1, gap.stop, gap.marker
    p0, p3 = pos[a, j], pos[b, j]
    span = t[b] - t[a]
    chord = (p3 - p0) / span
    ma = neighbour_tangent(t, pos[:, j], a, -1)
    mb = neighbour_tangent(t, pos[:, j], b, +1)
    ma = chord if ma is None else ma
    mb = chord if mb is None else mb
    p1 = p0 + ma * span / 3.0
    p2 = p3 - mb * span / 3.0
    u = ((t[gap.start:gap.stop] - t[a]) / span)[:, None]
    w = 1.0 - u
    return w**3 * p0 + 3 * w**2 * u * p1 + 3 * w * u**2 * p2 + u**3 * p3


class BezierFill(FillStage):
    """Cubic Bezier gap filling with tangent control points (paper, II-C); long gaps stay gaps."""

    name = "bezier"
    version = "1"

    class Config(FillConfig):
        """``max_gap_s`` and ``min_confidence`` (:class:`~kinegait.stages.common.gaps.FillConfig`)."""

    config: Config  # what Stage.__init__ stores (typed StageConfig there)

    def fill(self, ctx: StageContext, markers: Markers) -> Markers:
        return apply_fill(markers, bezier_gap, self.config.max_gap_s, self.config.min_confidence)
