"""Rigid-segment gap filling: a missing marker rebuilt from the other markers of its segment."""

from __future__ import annotations

import numpy as np
from kinegait.stages.common.gaps import FillConfig, Gap, apply_fill
from kinegait.stages.common.sagittal import lateral_axis
from kinegait.stages.fill.bezier import bezier_gap
from pydantic import Field

from kinegait.artifacts import Markers
from kinegait.stage import FillStage, StageContext

#: Near-rigid marker groups of the sagittal model (suffixes after ``R_`` / ``L_``).
SEGMENTS: dict[str, tuple[str, str, str]] = {
    "thigh": ("HIP", "FEM", "KNE"),
    "foot": ("ANK", "HEE", "TOE"),
}


def segment_frames(p: np.ndarray, q: np.ndarray, lateral: np.ndarray) -> np.ndarray:
    """Orthonormal frames (T, 3, 3), columns e1, e2, e3, from two markers of a segment.

    e1 points from ``p`` to ``q``; e2 is the lateral (medio-lateral) axis made orthogonal to
    e1; e3 = e1 x e2. Rows with a missing marker are NaN.
    """
    e1 = q - p
    e1 = e1 / np.linalg.norm(e1, axis=-1, keepdims=True)
    e2 = lateral[None, :] - np.sum(e1 * lateral[None, :], axis=-1, keepdims=True) * e1
    e2 = e2 / np.linalg.norm(e2, axis=-1, keepdims=True)
    e3 = np.cross(e1, e2)
    return np.stack([e1, e2, e3], axis=-1)


def rigid_gap(t: np.ndarray, pos: np.ndarray, gap: Gap, partners: tuple[int, int], lateral: np.ndarray,
              ref_samples: int = 5) -> np.ndarray | None:
    """Rebuild marker ``gap.marker`` in the gap from its two segment partners.

    The marker's coordinates in the partners' segment frame (see :func:`segment_frames`) are
    averaged over up to ``ref_samples`` frames before and after the gap where all three
    markers are seen, blended linearly in time across the gap (soft tissue and marker
    placement make segments only near-rigid), and mapped back with the frames inside the gap.
    Returns None when a partner is missing inside the gap or no reference frame exists.
    """
    j = gap.marker
    i, k = partners
    ok = np.all(np.isfinite(pos[:, [i, k, j]]), axis=(1, 2))
    inside = slice(gap.start, gap.stop)
    if not np.all(np.isfinite(pos[inside][:, [i, k]])):
        return None
    before = np.flatnonzero(ok[: gap.start])[-ref_samples:]
    after = np.flatnonzero(ok[gap.stop:])[:ref_samples] + gap.stop
    if before.size == 0 and after.size == 0:
        return None

    def local(idx: np.ndarray) -> np.ndarray:
        frames = segment_frames(pos[idx, i], pos[idx, k], lateral)
        return np.einsum("tba,tb->ta", frames, pos[idx, j] - pos[idx, i]).mean(axis=0)

    cb = local(before) if before.size else None
    ca = local(after) if after.size else None
    tt = t[inside]
    if cb is not None and ca is not None:
        u = ((tt - t[before[-1]]) / (t[after[0]] - t[before[-1]]))[:, None]
        c = (1 - u) * cb + u * ca
    elif cb is not None:
        c = np.broadcast_to(cb, (tt.size, 3))
    else:
        assert ca is not None  # before or after has frames (returned above otherwise)
        c = np.broadcast_to(ca, (tt.size, 3))
    frames = segment_frames(pos[inside, i], pos[inside, k], lateral)
    return pos[inside, i] + np.einsum("tab,tb->ta", frames, c)


class RigidSegmentFill(FillStage):
    """Rebuild missing markers from their segment (thigh, foot triangle); Bezier for short gaps and as fallback."""

    name = "rigid-segment"
    version = "1"

    class Config(FillConfig):
        max_gap_s: float = Field(1.0, ge=0, description="longest gap rebuilt from the segment's other markers, s")
        fallback_max_gap_s: float = Field(0.3, ge=0, description="longest gap bridged by the cubic Bezier fallback, s")
        rigid_min_gap_s: float = Field(0.15, ge=0, description="shorter gaps are bridged by cubic Bezier, which is more accurate there (benchmarks/gapfill.py), s")
        ref_samples: int = Field(5, ge=1, description="frames on each side of a gap used to learn the marker's local position, samples")
        keep_shank_length: bool = Field(False, description="rescale a Bezier-filled knee or ankle to the median shank length (off: skin motion makes it worse on real data)")

    config: Config  # what Stage.__init__ stores (typed StageConfig there)

    def fill(self, ctx: StageContext, markers: Markers) -> Markers:
        cfg = self.config
        labels = list(markers.labels)
        lat = np.zeros(3)
        lat[lateral_axis(markers.vertical_axis, markers.progression_axis)] = 1.0
        partners: dict[int, tuple[int, int]] = {}
        for side in ("R", "L"):
            for names in SEGMENTS.values():
                idx = [labels.index(f"{side}_{n}") if f"{side}_{n}" in labels else None for n in names]
                for a in range(3):
                    me = idx[a]
                    o1, o2 = (idx[b] for b in range(3) if b != a)
                    if me is not None and o1 is not None and o2 is not None:
                        partners[me] = (o1, o2)
        used_fallback: list[Gap] = []

        def kernel(t: np.ndarray, pos: np.ndarray, gap: Gap) -> np.ndarray | None:
            if gap.marker in partners and gap.duration_s >= cfg.rigid_min_gap_s:
                got = rigid_gap(t, pos, gap, partners[gap.marker], lat, cfg.ref_samples)
                if got is not None:
                    return got
            if gap.duration_s <= cfg.fallback_max_gap_s + 1e-9:
                used_fallback.append(gap)
                return bezier_gap(t, pos, gap)
            return None

        out = apply_fill(markers, kernel, max(cfg.max_gap_s, cfg.fallback_max_gap_s), cfg.min_confidence)
        if cfg.keep_shank_length and used_fallback:
            out = _keep_shank_length(out, markers, used_fallback)
        return out


def _keep_shank_length(out: Markers, original: Markers, gaps: list[Gap]) -> Markers:
    """Rescale fallback-filled knee/ankle samples so the knee-ankle distance stays at its median."""
    labels = list(out.labels)
    pos = np.array(out.position_m, copy=True)
    orig = np.asarray(original.position_m)
    for g in gaps:
        name = labels[g.marker]
        side, part = name.split("_", 1) if "_" in name else ("", name)
        if part not in ("KNE", "ANK") or f"{side}_KNE" not in labels or f"{side}_ANK" not in labels:
            continue
        kn, an = labels.index(f"{side}_KNE"), labels.index(f"{side}_ANK")
        seen = np.all(np.isfinite(orig[:, [kn, an]]), axis=(1, 2))
        if not seen.any():
            continue
        length = float(np.median(np.linalg.norm(orig[seen, an] - orig[seen, kn], axis=-1)))
        other = an if g.marker == kn else kn
        sl = slice(g.start, g.stop)
        vec = pos[sl, g.marker] - pos[sl, other]
        norm = np.linalg.norm(vec, axis=-1, keepdims=True)
        ok = np.isfinite(orig[sl, other]).all(axis=-1, keepdims=True) & (norm > 0)
        pos[sl, g.marker] = np.where(ok, pos[sl, other] + vec / np.where(norm > 0, norm, 1) * length, pos[sl, g.marker])
    kept = out.replace(position_m=pos)
    assert isinstance(kept, Markers)  # replace() keeps the type; the core annotates it as Artifact
    return kept
