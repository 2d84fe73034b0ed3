"""Trajectories prepared for gait analysis: resampled to a uniform rate, projected on the
sagittal plane (``h`` forward along the walking direction, ``v`` up; metres)."""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from kinegait.stages.common.sagittal import resample_uniform, sagittal

from kinegait.artifacts import Markers
from kinegait.hashing import ArrayHasher, hash_json


@dataclass(frozen=True)
class SagittalTrial:
    """One trial's sagittal trajectories on a uniform grid (``time_s`` seconds from the first frame)."""

    time_s: np.ndarray  # (N,)
    h: np.ndarray  # (N, M) m, forward
    v: np.ndarray  # (N, M) m, up
    filled: np.ndarray  # (N, M) bool
    valid: np.ndarray  # (N,) bool
    labels: tuple[str, ...]
    rate_hz: float
    #: the recording's own (median) frame interval before resampling, s; 0 = unknown (use 1 / rate_hz)
    frame_s: float = 0.0

    @property
    def source_frame_s(self) -> float:
        """The recording's frame interval, s (the resampling grid's when unknown)."""
        return self.frame_s if self.frame_s > 0 else 1.0 / self.rate_hz

    def has(self, name: str) -> bool:
        return name in self.labels and bool(np.isfinite(self.h[:, self.labels.index(name)]).any())

    def hv(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(h, v) of marker ``name``; all-NaN when the marker is absent."""
        if name not in self.labels:
            nan = np.full(self.time_s.shape, np.nan)
            return nan, nan.copy()
        j = self.labels.index(name)
        return self.h[:, j], self.v[:, j]

    def first_available(self, side: str, parts: tuple[str, ...]) -> tuple[str | None, np.ndarray, np.ndarray]:
        """The first of ``parts`` (e.g. ("HEE", "ANK")) seen for ``side``; (None, NaN, NaN) if none."""
        for p in parts:
            name = f"{side}_{p}"
            if self.has(name):
                h, v = self.hv(name)
                return name, h, v
        nan = np.full(self.time_s.shape, np.nan)
        return None, nan, nan.copy()

    def pelvis_h(self) -> np.ndarray:
        """Horizontal pelvis proxy: the better-seen hip marker, its gaps bridged by the other hip
        shifted by their median offset (the far hip is often hidden from the camera)."""
        names = [n for n in ("R_HIP", "L_HIP") if self.has(n)]
        if not names:
            return np.full(self.time_s.shape, np.nan)
        cols = [self.hv(n)[0] for n in names]
        cols.sort(key=lambda c: -int(np.isfinite(c).sum()))
        out = cols[0].copy()
        if len(cols) == 2:
            both = np.isfinite(cols[0]) & np.isfinite(cols[1])
            off = float(np.median(cols[0][both] - cols[1][both])) if both.any() else 0.0
            miss = ~np.isfinite(out) & np.isfinite(cols[1])
            out[miss] = cols[1][miss] + off
        return out


#: recent :func:`prepare` results by content (see there); a few trials' worth per process
_PREPARED: OrderedDict[str, SagittalTrial] = OrderedDict()
_PREPARED_MAX = 8
_PREPARED_LOCK = threading.Lock()


def clear_prepared() -> None:
    """Forget this process's shared :func:`prepare` results (benchmarks: a pass must not reuse the last pass's)."""
    with _PREPARED_LOCK:
        _PREPARED.clear()


def _content_key(markers: Markers, rate_hz: float, max_gap_s: float) -> str:
    """Digest of everything :func:`prepare` reads: the arrays' contents, the labels and axes."""
    arrays = ArrayHasher()
    for name in ("time_s", "position_m", "filled", "valid"):
        arrays.update(name, getattr(markers, name))
    return hash_json({"arrays": arrays.hexdigest(), "labels": list(markers.labels), "vertical": markers.vertical_axis,
                      "progression": markers.progression_axis, "rate_hz": float(rate_hz), "max_gap_s": float(max_gap_s)})


def prepare(markers: Markers, rate_hz: float = 100.0, max_gap_s: float = 0.3) -> SagittalTrial:
    """Resample ``markers`` to ``rate_hz`` on their real timestamps and project them sagittally.

    The result's arrays are read-only: a result is shared by every caller with the same input
    content (the events and the analysis node of a pipeline prepare the same trajectories; the
    resampling, ~10 ms a 4-s trial, is then done once per process). The key is a digest of the
    input's contents (:class:`kinegait.hashing.ArrayHasher`), so equal content gives the same,
    deterministic result whatever object carries it.
    """
    key = _content_key(markers, rate_hz, max_gap_s)
    with _PREPARED_LOCK:
        hit = _PREPARED.get(key)
        if hit is not None:
            _PREPARED.move_to_end(key)
            return hit
    r = resample_uniform(markers.time_s, markers.position_m, markers.filled, markers.valid, rate_hz, max_gap_s)
    h, v = sagittal(r.position_m, markers.vertical_axis, markers.progression_axis)
    dt = np.diff(np.asarray(markers.time_s, dtype=np.float64))
    frame_s = float(np.median(dt)) if dt.size else 0.0
    time_s, h, v, filled, valid = (np.array(a, copy=True) for a in (r.time_s, h, v, r.filled, r.valid))
    for a in (time_s, h, v, filled, valid):
        a.flags.writeable = False
    out = SagittalTrial(time_s, h, v, filled, valid, tuple(markers.labels), rate_hz, frame_s)
    with _PREPARED_LOCK:
        _PREPARED[key] = out
        while len(_PREPARED) > _PREPARED_MAX:
            _PREPARED.popitem(last=False)
    return out
