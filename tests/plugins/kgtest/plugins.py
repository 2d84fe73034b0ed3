"""Small but real stages for testing the framework (not gait algorithms)."""

from __future__ import annotations

import fnmatch
import time
from pathlib import Path
from typing import ClassVar

import numpy as np
import yaml
from pydantic import Field

from kinegait.artifacts import Blobs, DispatchReceipt, GaitResult, Markers
from kinegait.stage import (
    AnalyzeStage,
    DetectStage,
    DispatchStage,
    FillStage,
    IdentifyStage,
    Port,
    SourceStage,
    StageConfig,
    StageContext,
)
from kinegait.store import TrialStore


def synth_frames(n_frames: int, seed: int, n_spots: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frames with ``n_spots`` bright 5x5 squares moving right by 1 px per frame."""
    rng = np.random.default_rng(seed)
    ir = rng.integers(100, 400, size=(n_frames, 424, 512), dtype=np.uint16)
    depth = np.full((n_frames, 424, 512), 2500, np.uint16)
    starts = rng.integers(20, 200, size=(n_spots, 2))
    for t in range(n_frames):
        for u0, v0 in starts:
            u, v = u0 + t, v0 + 40
            ir[t, v - 2:v + 3, u - 2:u + 3] = 65535
            depth[t, v - 2:v + 3, u - 2:u + 3] = 0
    ts = (np.arange(n_frames, dtype=np.int64) * 33333) + 1_000_000
    return ir, depth, ts


class SynthSource(SourceStage):
    """Synthetic frames described by a small YAML file (n_frames, seed, spots)."""

    name = "kg-synth"
    version = "1"

    class Config(StageConfig):
        block_frames: int = Field(16, description="frames generated per block (streamed to the store)")

    @classmethod
    def accepts(cls, src: str) -> bool:
        return src.endswith(".synth.yaml")

    def materialize(self, ctx: StageContext, src: str, store: TrialStore) -> None:
        spec = yaml.safe_load(Path(src).read_text())
        if not isinstance(spec, dict) or "n_frames" not in spec:
            raise ValueError(f"{src}: expected a mapping with n_frames")
        ir, depth, ts = synth_frames(int(spec["n_frames"]), int(spec.get("seed", 0)), int(spec.get("spots", 3)))
        w = store.frames_writer()
        for a in range(0, len(ts), self.config.block_frames):
            b = a + self.config.block_frames
            w.append(ir[a:b], depth[a:b], ts[a:b])
        store.update_info(subject_id=str(spec.get("subject", "unknown")), frame_rate_hz=30.0)


class BrightSpots(DetectStage):
    """Saturated-pixel blobs by connected components (test detector)."""

    name = "kg-bright"
    version = "1"

    class Config(StageConfig):
        threshold_counts: int = Field(60000, description="IR threshold, counts")
        max_blobs: int = Field(8, description="blob slots per frame")
        sleep_s: float = Field(0.0, description="artificial delay per chunk, s (crash tests)")

    def run(self, ctx: StageContext, **inputs):
        import cv2

        frames = inputs["frames"]
        if self.config.sleep_s and ctx.frames is not None and ctx.frames.start > 0:
            time.sleep(self.config.sleep_s)
        n = frames.ir.shape[0]
        k = self.config.max_blobs
        cen = np.full((n, k, 2), np.nan, np.float32)
        rad = np.zeros((n, k), np.float32)
        for t in range(n):
            mask = (np.asarray(frames.ir[t]) >= self.config.threshold_counts).astype(np.uint8)
            num, _lab, stats, cents = cv2.connectedComponentsWithStats(mask)
            order = np.argsort(cents[1:, 0])[:k] + 1 if num > 1 else []
            for j, c in enumerate(order):
                cen[t, j] = cents[c]
                rad[t, j] = np.sqrt(stats[c, cv2.CC_STAT_AREA] / np.pi)
        return {"blobs": Blobs(centroid_px=cen, radius_px=rad, score=(rad > 0).astype(np.float32),
                               n_contours=(rad > 0).astype(np.int16),
                               threshold=np.full(n, self.config.threshold_counts, np.float32))}


class CollectMarkers(IdentifyStage):
    """Labels blobs by slot order and back-projects them at the frame's median depth (test identifier)."""

    name = "kg-collect"
    version = "1"
    inputs: ClassVar = {"blobs": Port(Blobs)}

    class Config(StageConfig):
        n_markers: int = Field(3, description="markers to keep")

    def run(self, ctx: StageContext, **inputs):
        blobs: Blobs = inputs["blobs"]
        n = blobs.centroid_px.shape[0]
        m = min(self.config.n_markers, blobs.centroid_px.shape[1])
        k = ctx.trial.intrinsics
        uv = blobs.centroid_px[:, :m].astype(np.float64)
        z = 2.5
        pos = np.stack([(uv[..., 0] - k.cx) * z / k.fx, (uv[..., 1] - k.cy) * z / k.fy, np.full(uv.shape[:2], z)], -1)
        found = ~np.isnan(uv[..., 0])
        return {"markers": Markers(labels=[f"m{i}" for i in range(m)], time_s=np.arange(n) / ctx.trial.frame_rate_hz,
                                   position_m=pos, centroid_px=uv.astype(np.float32),
                                   confidence=found.astype(np.float32), filled=np.zeros((n, m), bool),
                                   valid=found.all(axis=1) if m else np.zeros(n, bool))}


class ShiftMarkers(FillStage):
    """Adds a constant offset to every position (a stand-in for a fill variant)."""

    name = "kg-shift"
    version = "1"

    class Config(StageConfig):
        offset_m: float = Field(0.0, description="offset added to X, m")

    def fill(self, ctx: StageContext, markers: Markers) -> Markers:
        pos = np.array(markers.position_m, copy=True)
        pos[..., 0] += self.config.offset_m
        return markers.replace(position_m=pos)


class NoopFill(FillStage):
    """Returns the markers unchanged (framework overhead benchmark)."""

    name = "kg-noop"
    version = "1"

    def fill(self, ctx: StageContext, markers: Markers) -> Markers:
        return markers


class SlowFill(FillStage):
    """Sleeps, then returns the markers unchanged (interrupt tests)."""

    name = "kg-slow"
    version = "1"

    class Config(StageConfig):
        sleep_s: float = Field(1.0, description="delay, s")

    def fill(self, ctx: StageContext, markers: Markers) -> Markers:
        time.sleep(self.config.sleep_s)
        return markers


class FailOn(FillStage):
    """Raises for trials whose id matches a pattern (failure isolation tests)."""

    name = "kg-fail"
    version = "1"

    class Config(StageConfig):
        trial_pattern: str = Field("*bad*", description="fnmatch pattern of trial ids that fail")

    def fill(self, ctx: StageContext, markers: Markers) -> Markers:
        if fnmatch.fnmatch(ctx.trial.trial_id, self.config.trial_pattern):
            raise RuntimeError(f"deliberate failure for trial {ctx.trial.trial_id}")
        return markers


class Summary(AnalyzeStage):
    """Mean marker position per label (a stand-in for an analysis)."""

    name = "kg-summary"
    version = "1"

    def run(self, ctx: StageContext, **inputs):
        m: Markers = inputs["markers"]
        means = {lab: (np.nanmean(m.position_m[:, i], axis=0).tolist() if m.position_m.shape[0] else None)
                 for i, lab in enumerate(m.labels)}
        return {"gait": GaitResult(report={"trial": ctx.trial.trial_id, "subject": ctx.trial.subject_id,
                                           "mean_position_m": means},
                                   cycle_knee_deg=np.zeros((2, 0, 101)))}


class Orphan(AnalyzeStage):
    """Summarises markers when some node provides them (optional input; spec-validation tests)."""

    name = "kg-orphan"
    version = "1"
    inputs: ClassVar = {"markers": Port(Markers, optional=True)}

    def run(self, ctx: StageContext, **inputs):
        return {"gait": GaitResult(report={"trial": ctx.trial.trial_id, "subject": ctx.trial.subject_id},
                                   cycle_knee_deg=np.zeros((2, 0, 101)))}


class NoteDispatch(DispatchStage):
    """Writes the pipeline name and the report to a file; pretends one upload is still queued."""

    name = "kg-note"
    version = "1"

    def run(self, ctx: StageContext, **inputs):
        import json

        assert ctx.out_dir is not None and ctx.pipeline is not None
        f = ctx.out_dir / f"{ctx.trial.trial_id}.note.json"
        f.write_text(json.dumps({"pipeline": ctx.pipeline["name"], "report": inputs["gait"].report}))
        return {"receipt": DispatchReceipt(destination=str(ctx.out_dir), items=[{"file": str(f)}], queued=1)}

    def finalize_cohort(self, out_dir: Path, receipts) -> None:
        (out_dir / "notes-summary.txt").write_text("\n".join(sorted(i.trial_id for i, _r in receipts)))


class NoteFailuresDispatch(NoteDispatch):
    """kg-note whose cohort step also takes the trials the run could not deliver."""

    name = "kg-note-failures"

    def finalize_cohort(self, out_dir: Path, receipts, failures=None) -> None:
        import json

        super().finalize_cohort(out_dir, receipts)
        (out_dir / "notes-failures.json").write_text(json.dumps(failures))
