"""Source: marker trajectories from motion-capture files (C3D, TRC, realgait npz), no images.

``materialize`` reads the file with :mod:`kinegait.stages.common.mocap_io`, maps its markers to
the 14-marker sagittal model and writes

* ``mocap/``: arrays ``position_m`` (frame, marker, 3) float64 lab frame, metres, NaN = missing,
  and ``time_s`` (frame,); attrs ``labels``, ``rate_hz``, ``vertical_axis``,
  ``progression_axis``, ``marker_map``, ``marker_sources``;
* ``truth/``: attrs ``labels``, ``events`` ({side, kind, time_s}), ``motion_source`` and, where
  the file has a knee reference, arrays ``knee_ref_time_s`` (N,) and ``knee_ref_deg`` (N, 2)
  columns L, R (flexion positive).

Times are seconds from the first stored frame. ``load`` returns ``{"markers": Markers}``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from kinegait.stages.common.zarr_nodes import array_at, group_at, list_attr, read_array
from pydantic import Field

from kinegait.artifacts import Artifact, Markers
from kinegait.stage import Port, SourceStage, StageConfig, StageContext
from kinegait.store import StoreError, TrialStore

SUFFIXES = (".c3d", ".trc", ".npz")


def downsample(time_s: np.ndarray, position_m: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions linearly interpolated at ``rate_hz`` (a sample next to a missing one stays missing)."""
    t_new = np.arange(0.0, float(time_s[-1]) + 1e-9, 1.0 / rate_hz)
    out = np.empty((t_new.size, *position_m.shape[1:]))
    flat = position_m.reshape(position_m.shape[0], -1)
    for k in range(flat.shape[1]):
        out.reshape(t_new.size, -1)[:, k] = np.interp(t_new, time_s, flat[:, k])
    return t_new, out


def _write(group: Any, name: str, arr: np.ndarray, dims: tuple[str, ...]) -> None:
    a = group.create_array(name, shape=arr.shape, dtype=arr.dtype, chunks=tuple(max(1, s) for s in arr.shape),
                           dimension_names=dims, overwrite=True)
    if arr.size:
        a[...] = arr


class MocapSource(SourceStage):
    """Marker trajectories from C3D / TRC / realgait npz files (mocap_io), mapped to the 14-marker model."""

    name = "mocap"
    version = "3"  # 2: a TRC's Time column places its rows (a dropped frame is a NaN frame; mocap_io);
    # 3: a C3D's vertical axis is its POINT:Y_SCREEN where given (was guessed from the data, which
    # took the camera frame's +Y for up in kinegait's own C3D exports)
    outputs: ClassVar = {"markers": Port(Markers, "labelled marker trajectories, lab frame")}

    class Config(StageConfig):
        marker_map: str | None = Field(None, description="marker map name or YAML path; None picks the best shipped map")
        target_rate_hz: float = Field(0.0, ge=0.0, description="resample to this rate (e.g. 30 to mimic the Kinect); 0 keeps the file's rate, Hz")

    config: Config  # what Stage.__init__ stores (typed StageConfig there)

    @classmethod
    def accepts(cls, src: str) -> bool:
        return Path(src).suffix.lower() in SUFFIXES and Path(src).is_file()

    def materialize(self, ctx: StageContext, src: str, store: TrialStore) -> None:
        from kinegait.stages.common.mocap_io import load_motion, map_to_model

        motion = map_to_model(load_motion(src), self.config.marker_map)
        t = motion.time_s
        pos = np.asarray(motion.positions_m, dtype=np.float64)
        rate = float(motion.rate_hz)
        if pos.shape[0] < 2:
            raise ValueError(f"{src}: {pos.shape[0]} frame(s); a walking trial needs at least 2")
        if self.config.target_rate_hz:
            t, pos = downsample(t, pos, self.config.target_rate_hz)
            rate = self.config.target_rate_hz
            if pos.shape[0] < 2:  # a store of one frame was written (a rate in Hz given as a period?)
                raise ValueError(f"{src}: target_rate_hz {rate:g} Hz leaves {pos.shape[0]} frame of the "
                                 f"{float(motion.time_s[-1]):.3g} s capture; a walking trial needs at least 2 (the "
                                 "rate is in Hz)")
        g = store.group("mocap")
        _write(g, "position_m", pos, ("frame", "marker", "xyz"))
        _write(g, "time_s", t, ("frame",))
        g.attrs.update({"labels": list(motion.names), "rate_hz": rate, "source_rate_hz": float(motion.rate_hz),
                        "vertical_axis": motion.vertical_axis, "progression_axis": motion.progression_axis,
                        "marker_map": motion.meta.get("marker_map"),
                        "marker_sources": motion.meta.get("marker_sources", {})})
        tg = store.group("truth")
        tg.attrs.update({"labels": list(motion.names), "events": list(motion.events),
                         "motion_source": str(src), "meta": json.loads(json.dumps(motion.meta, default=str))})
        if motion.knee_ref is not None:
            kt, kd = motion.knee_ref
            _write(tg, "knee_ref_time_s", np.asarray(kt, np.float64), ("sample",))
            _write(tg, "knee_ref_deg", np.asarray(kd, np.float64), ("sample", "side"))
        store.update_info(sensor="mocap", frame_rate_hz=rate)

    def frame_count(self, store: TrialStore) -> int:
        return int(array_at(group_at(store.root, "mocap"), "time_s").shape[0]) if "mocap" in store.root else 0

    def load(self, store: TrialStore) -> dict[str, Artifact]:
        if "mocap" not in store.root:
            raise StoreError(f"{store.path}: no mocap/ group (was the trial read by the 'mocap' source?)")
        g = group_at(store.root, "mocap")
        for name in ("position_m", "time_s"):
            if name not in g:  # was zarr's bare KeyError: 'position_m'
                raise StoreError(f"{store.path}: mocap/{name} is missing: the store is damaged (re-import the trial)")
        pos = read_array(g, "position_m", np.float64)
        time_s = read_array(g, "time_s")
        labels = list_attr(g, "labels")
        if pos.ndim != 3 or pos.shape[1:] != (len(labels), 3) or time_s.shape != (pos.shape[0],):
            # the stages indexed past the short axis: "IndexError: index 12 is out of bounds"
            raise StoreError(f"{store.path}: mocap/position_m has shape {pos.shape} and mocap/time_s {time_s.shape}, "
                             f"expected (frames, {len(labels)}, 3) for its {len(labels)} labels and (frames,): the "
                             "store is damaged (re-import the trial)")
        n, m = pos.shape[0], pos.shape[1]
        found = np.all(np.isfinite(pos), axis=-1)
        return {"markers": Markers(
            labels=labels, time_s=time_s, position_m=pos,
            centroid_px=np.full((n, m, 2), np.nan, np.float32), confidence=found.astype(np.float32),
            filled=np.zeros((n, m), bool), valid=np.ones(n, bool), frame="lab",
            vertical_axis=str(g.attrs["vertical_axis"]), progression_axis=str(g.attrs["progression_axis"]))}
