"""Cost terms shared by the upper-body and foot models of the subject-model labeller.

The labellers (:mod:`kinegait.stages.common.upper_body_model`, :mod:`kinegait.stages.common.foot_model`;
paper, Section II-C) score every label hypothesis of a frame as a sum of per-candidate terms and
segment-length terms between labelled pairs. Both sum their terms with :func:`sum_columns` (so a
batch of frames gets the same costs bit for bit as one frame) and score a segment with
:func:`pair_misfit`. Distances in metres.
"""

from __future__ import annotations

import numpy as np

__all__ = ["pair_misfit", "sum_columns"]


def sum_columns(terms: list[np.ndarray]) -> np.ndarray:
    """``np.stack(terms, axis=-1).sum(axis=-1)`` bit for bit, without the (F, M, k) temporary and
    numpy's slow reduction over a short last axis: numpy adds fewer than 8 elements in order (its
    pairwise summation starts at 8 elements), so fewer than 8 terms are added one after the other."""
    if len(terms) >= 8:
        return np.stack(terms, axis=-1).sum(axis=-1)
    out = terms[0]
    for term in terms[1:]:
        out = out + term
    return out


def pair_misfit(d: np.ndarray, dm: float, both: np.ndarray) -> np.ndarray:
    """Pair term of a segment of model length ``dm`` (m) over distances ``d`` (m) where ``both``
    candidates are labelled: a fitting pair earns up to -1, a misfit costs up to +1."""
    return both * (np.minimum(np.abs(d - dm) / (0.25 * dm), 2.0) - 1.0)
